"""Time to a stepping walk: LAPP (scripted teacher) and the PPO baseline, each trained alone on the machine.

The criterion (at a 1.0 m/s command, ``lapp eval --command 1.0``): velocity error < 0.1 m/s, at least 1.5
touch-downs per second on every foot, mean foot slip < 0.1 m/s, no falls.  Each run trains for at most
``--budget-min`` minutes (or ``--iterations``), saving a checkpoint every ``--eval-every`` iterations; after
it ends every checkpoint is evaluated (so evaluation never competes with training for the cores) and the
first that meets the criterion gives the minutes (from the start of ``lapp train`` to that checkpoint's
save) and env steps to criterion.

    .venv/bin/python benchmarks/bench_time_to_walk.py --seeds 0 1 2 --budget-min 10
    .venv/bin/python benchmarks/bench_time_to_walk.py --modes ppo --seeds 0 --set reward.torques.weight=-1e-5

A long benchmark (tens of minutes), not in CI.  Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import operator
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lapp_cli.sweep.runner import checkpoint_points

ROOT = Path(__file__).resolve().parents[1]
LAPP = str(Path(sys.executable).parent / "lapp")
CRITERION = {"velocity_error": (operator.lt, 0.1), "touchdown_rate": (operator.ge, 1.5),
             "foot_slip": (operator.lt, 0.1), "fall_rate": (operator.eq, 0.0)}


def train(task: str, mode: str, seed: int, args: argparse.Namespace, root: Path) -> tuple[Path, float]:
    """Train one run; returns its folder and the wall-clock start (epoch seconds)."""
    cmd = [LAPP, "train", task, "--seed", str(seed), "--iterations", str(args.iterations), "--run-dir", str(root),
           "--set", f"train.save_interval={args.eval_every}"]
    cmd += ["--no-preference"] if mode == "ppo" else []
    cmd += [a for item in args.set for a in ("--set", item)]
    start = time.time()
    try:
        subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                       timeout=args.budget_min * 60, check=True)
    except subprocess.TimeoutExpired:
        pass  # the budget is spent: the checkpoints saved so far are what the run reached
    except subprocess.CalledProcessError as exc:
        raise SystemExit(f"{mode} seed {seed}: lapp train failed: {exc.stderr.strip()[-400:]}") from None
    runs = sorted((root / Path(task).stem).iterdir())
    return runs[-1], start


def evaluate(run: Path, iteration: int, episodes: int) -> dict[str, float]:
    out = subprocess.run([LAPP, "eval", str(run), "--checkpoint", str(iteration), "--command", "1.0",
                          "--metric", "velocity_tracking,gait,fall_rate", "--episodes", str(episodes), "--json"],
                         cwd=ROOT, capture_output=True, text=True, timeout=600, check=True)
    rows = json.loads(out.stdout)["metrics"]
    feet = [rows[f"touchdown_rate_{f}"]["mean"] for f in ("FL", "FR", "RL", "RR")]
    return {"velocity_error": rows["velocity_error"]["mean"], "touchdown_rate": min(feet),
            "foot_slip": rows["foot_slip"]["mean"], "fall_rate": rows["fall_rate"]["mean"],
            "forward_velocity": rows["forward_velocity"]["mean"]}


def meets(metrics: dict[str, float]) -> bool:
    return all(op(metrics[name], bound) for name, (op, bound) in CRITERION.items())


def one_run(task: str, mode: str, seed: int, args: argparse.Namespace, root: Path) -> dict[str, float | None]:
    run, start = train(task, mode, seed, args, root)
    reached: dict[str, float | None] = {"minutes": None, "env_steps": None, "iteration": None}
    last: dict[str, float] = {}
    saved_checkpoints = checkpoint_points(run)  # lapp's own reader of a run's checkpoint metadata
    for iteration, saved, steps, *_ in saved_checkpoints:
        if iteration < args.eval_from and iteration != saved_checkpoints[-1][0]:
            continue
        last = evaluate(run, iteration, args.episodes)
        print(f"  {mode:<5} seed {seed} it {iteration:>5} {(saved - start) / 60:6.1f} min  "
              + "  ".join(f"{k} {v:.3f}" for k, v in last.items()), flush=True)
        if meets(last):
            reached = {"minutes": (saved - start) / 60, "env_steps": steps, "iteration": iteration}
            break
    return {**reached, **{f"last_{k}": v for k, v in last.items()}, "run": str(run)}  # type: ignore[dict-item]


def machine_speed() -> float:
    """Raw ``mujoco.batch`` policy steps/s of the plane model at 512 envs: this machine's speed today."""
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_env import measure

    return measure(512, chunks=6, chunk_steps=5)["raw_policy_steps_s"]


def over_budget(values: list[float | None]) -> list[float]:
    """A seed that did not reach the criterion counts as infinitely slow."""
    return [math.inf if v is None else v for v in values]


def spread(values: list[float | None], budget: float) -> str:
    """Median and range over every seed; a seed that did not reach the criterion shows as over the budget."""
    if not values:
        return "n/a"
    shown = over_budget(values)
    text = lambda v: f"> {budget:.1f}" if math.isinf(v) else f"{v:.1f}"  # noqa: E731
    return f"{text(statistics.median(shown))} ({text(min(shown))} to {text(max(shown))})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="plane")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--modes", nargs="+", default=["lapp", "ppo"], choices=["lapp", "ppo"])
    parser.add_argument("--budget-min", type=float, default=10.0, help="wall-clock budget of one run")
    parser.add_argument("--iterations", type=int, default=2000, help="iteration cap of one run")
    parser.add_argument("--eval-every", type=int, default=25, help="iterations between evaluated checkpoints")
    parser.add_argument("--eval-from", type=int, default=0, help="skip checkpoints before this iteration")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--set", action="append", default=[], help="KEY=VALUE passed to every lapp train")
    parser.add_argument("--run-dir", type=Path, default=None, help="keep the runs here (default: a temp dir)")
    args = parser.parse_args()
    root = args.run_dir or Path(tempfile.mkdtemp(prefix="time_to_walk_"))
    machine = machine_speed()
    print(f"machine: raw MuJoCo stepping of the plane model, 512 envs: {machine:.0f} policy steps/s "
          "(minutes scale with it; compare runs of different days by env steps)")
    print(f"task {args.task}, seeds {args.seeds}, budget {args.budget_min} min, checkpoints every "
          f"{args.eval_every} it, overrides {args.set or 'none'}, runs in {root}")
    results: dict[str, list[dict[str, float | None]]] = {m: [] for m in args.modes}
    for seed in args.seeds:
        for mode in args.modes:
            results[mode].append(one_run(args.task, mode, seed, args, root / mode))
    print(f"\n{'mode':<6}{'seed':>5}{'minutes':>9}{'env steps':>11}{'iteration':>10}{'last error':>11}"
          f"{'last td/s':>10}{'last slip':>10}{'last falls':>11}")
    metrics: dict[str, float] = {"machine_raw_policy_steps_s": round(machine, 1)}
    for mode, rows in results.items():
        for seed, r in zip(args.seeds, rows, strict=True):
            shown = [f"{r[k]:.1f}" if isinstance(r[k], float) else ("-" if r[k] is None else str(r[k]))
                     for k in ("minutes", "env_steps", "iteration")]
            print(f"{mode:<6}{seed:>5}{shown[0]:>9}{shown[1]:>11}{shown[2]:>10}{r['last_velocity_error']:>11.3f}"
                  f"{r['last_touchdown_rate']:>10.2f}{r['last_foot_slip']:>10.3f}{r['last_fall_rate']:>11.2f}")
        minutes: list[float | None] = [r["minutes"] for r in rows]
        reached = sum(m is not None for m in minutes)
        print(f"{mode}: reached in {reached}/{len(rows)} seeds; minutes median (range) over all seeds "
              f"{spread(minutes, args.budget_min)}")
        metrics[f"{mode}_reached"] = reached
        median = statistics.median(over_budget(minutes))
        if math.isfinite(median):  # the median seed reached it
            metrics[f"{mode}_minutes_median"] = round(median, 2)
            metrics[f"{mode}_env_steps_median"] = statistics.median(over_budget([r["env_steps"] for r in rows]))
        if reached == len(rows):
            metrics[f"{mode}_minutes_max"] = round(max(over_budget(minutes)), 2)
    print(json.dumps({"benchmark": "time_to_walk", "metrics": metrics}))


if __name__ == "__main__":
    main()
