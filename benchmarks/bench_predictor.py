"""Preference predictor: fit time (batched ensemble vs one member at a time), validation accuracy of the
paper size and the CPU preset, inference cost in the rollout against one MuJoCo env step.

Data: synthetic labelled pairs (``lapp_cli.predictor.synthetic``, hidden touch-down preference: needs
history), 24-step segments, the default 15 predictor inputs.

    .venv/bin/python benchmarks/bench_predictor.py [--threads 1] [--cap-epochs 2] [--full]

Paper-size fits take tens of minutes on 2 CPU cores, so by default the timing fits run ``--cap-epochs``
epochs per member and the full fit time is extrapolated from the measured seconds per member-epoch
(labelled "extrapolated"); ``--full`` runs them to the end instead.  The accuracy section trains both
sizes to the end with ``--accuracy-members`` members (paper size: ~20 min of the ~45 min a default run
takes on 2 shared cores; ``--skip-accuracy`` leaves it out).  Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from lapp_cli.predictor import FeatureLayout, NetConfig, PreferenceReward, apply_preset, fit_ensemble
from lapp_cli.predictor.networks import init_params
from lapp_cli.predictor.presets import PRESETS
from lapp_cli.predictor.synthetic import hidden_rewards, labelled_pairs, segments
from lapp_cli.spec.models import PreferenceSpec, SimSpec, StateSpec

LAYOUT = FeatureLayout.from_spec(StateSpec())
KIND = "touchdowns"


def data(n_pairs: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    pairs = labelled_pairs(n_pairs, steps=24, kind=KIND, seed=seed)
    return LAYOUT.assemble(pairs.segments), pairs.label


def held_out_accuracy(reward: PreferenceReward, n_pairs: int = 1000) -> float:
    seg = segments(2 * n_pairs, 24, KIND, np.random.default_rng(777))
    pred = reward.segment_rewards(LAYOUT.assemble(seg)).sum(-1).numpy().reshape(-1, 2)
    true = hidden_rewards(seg, KIND).sum(-1).reshape(-1, 2)
    strict = true[:, 0] != true[:, 1]
    return float(((pred[:, 1] > pred[:, 0]) == (true[:, 1] > true[:, 0]))[strict].mean())


def timed_fit(spec: PreferenceSpec, feats: np.ndarray, labels: np.ndarray, group_size: int | None):
    start = time.perf_counter()
    reward, report = fit_ensemble(feats, labels, spec, seed=1, group_size=group_size)
    return reward, report, time.perf_counter() - start


def bench_fit(args: argparse.Namespace, feats: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    out: dict[str, float] = {}
    paper = apply_preset(PreferenceSpec(seq_len=8), "paper")
    cap = paper if args.full else paper.model_copy(update={"n_min": args.cap_epochs, "n_max": args.cap_epochs})
    print(f"\n## fit: {len(labels)} pairs x 24 steps, seq_len 8, M = {paper.ensemble_size}, keep {paper.keep}")
    print(f"{'model':<30}{'mode':<12}{'epochs':>14}{'seconds':>10}{'s/member-epoch':>16}{'val acc':>9}"
          f"{'held-out':>9}")
    cpu = apply_preset(PreferenceSpec(seq_len=8), "cpu")
    m = paper.ensemble_size
    rows = [("paper 6x128x8", cap, "batched", m), ("paper 6x128x8", cap, "sequential", 1),
            ("cpu preset", cpu, "batched", m), ("cpu preset", cpu, "sequential", 1)]
    for name, spec, mode, group in rows:
        reward, report, seconds = timed_fit(spec, feats, labels, group)
        epochs = sum(m.epochs for m in report.members)
        per = seconds / epochs
        key = f"{'paper' if name.startswith('paper') else 'cpu'}_{mode}"
        out[f"fit_{key}_s_per_member_epoch"] = per
        capped = spec is cap and not args.full
        acc = "capped" if capped else f"{report.val_accuracy:.3f}"
        held = "capped" if capped else f"{held_out_accuracy(reward):.3f}"
        print(f"{name:<30}{mode:<12}{epochs:>14}{seconds:>10.1f}{per:>16.3f}{acc:>9}{held:>9}")
        if not capped:
            out[f"fit_{key}_s"] = seconds
            out[f"fit_{key}_epochs"] = epochs
            out[f"val_accuracy_{key}"] = report.val_accuracy
            out[f"heldout_accuracy_{key}"] = held_out_accuracy(reward)
    for mode in ("batched", "sequential"):
        per = out[f"fit_paper_{mode}_s_per_member_epoch"]
        lo, hi = paper.ensemble_size * (paper.n_min + 1), paper.ensemble_size * paper.n_max
        if not args.full:
            print(f"paper {mode}: extrapolated full fit {per * lo / 60:.1f}-{per * hi / 60:.1f} min "
                  f"({lo}-{hi} member-epochs: every member stopping at the first chance .. at n_max)")
            out[f"fit_paper_{mode}_extrapolated_min_low"] = per * lo / 60
            out[f"fit_paper_{mode}_extrapolated_min_high"] = per * hi / 60
    for size in ("paper", "cpu"):
        out[f"fit_{size}_batched_speedup"] = (out[f"fit_{size}_sequential_s_per_member_epoch"]
                                              / out[f"fit_{size}_batched_s_per_member_epoch"])
    return out


def bench_accuracy(args: argparse.Namespace, feats: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """Validation accuracy of both sizes, trained to the end (paper rules), with a smaller ensemble."""
    m = args.accuracy_members
    print(f"\n## accuracy, trained to the end: M = {m}, keep {min(3, m)}, seq_len 8 (paper n_min/n_max/alpha)")
    print(f"{'preset':<10}{'epochs/member':>16}{'seconds':>10}{'val acc':>9}{'held-out':>10}")
    out = {}
    for name in ("paper", "cpu"):
        spec = apply_preset(PreferenceSpec(seq_len=8, ensemble_size=m, keep=min(3, m)), name)
        reward, report, seconds = timed_fit(spec, feats, labels, None)
        held = held_out_accuracy(reward)
        epochs = "/".join(str(x.epochs) for x in report.members)
        print(f"{name:<10}{epochs:>16}{seconds:>10.1f}{report.val_accuracy:>9.3f}{held:>10.3f}")
        out[f"accuracy_{name}_val"] = report.val_accuracy
        out[f"accuracy_{name}_heldout"] = held
        out[f"accuracy_{name}_fit_s"] = seconds
    return out


def env_step_ms(num_envs: int) -> float | None:
    try:
        from lapp_backends.mujoco import MujocoBackend

        backend = MujocoBackend(SimSpec(num_envs=num_envs))
    except Exception as exc:  # the backend may not exist yet in this checkout
        print(f"MuJoCo backend unavailable ({type(exc).__name__}: {exc})")
        return None
    backend.reset()
    actions = torch.zeros(num_envs, backend.num_actions)
    backend.step(actions)
    ms = ms_per_call(lambda: backend.step(actions), repeats=10)
    backend.close()
    return ms


def reward_model(layers: int, embed: int, heads: int, seq_len: int, members: int = 3) -> PreferenceReward:
    cfg = NetConfig("transformer", LAYOUT.dim, seq_len, layers, embed, heads)
    params = init_params(cfg, [torch.Generator().manual_seed(i) for i in range(members)])
    return PreferenceReward(cfg, params, torch.zeros(LAYOUT.dim), torch.ones(LAYOUT.dim))


def ms_per_call(fn, repeats: int, rounds: int = 3) -> float:
    """Best of ``rounds`` averages: the CPU is shared, the minimum is the least disturbed number."""
    fn()
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - start) / repeats * 1000)
    return best


def bench_inference(args: argparse.Namespace) -> dict[str, float]:
    out: dict[str, float] = {}
    envs = (256, 1024)
    env_ms = {n: env_step_ms(n) for n in envs}
    print("\n## inference, 3 kept members (ms per policy step; 'stream' = one token per step, cached keys)")
    for n in envs:
        shown = "n/a" if env_ms[n] is None else f"{env_ms[n]:.1f} ms"
        print(f"MuJoCo env step, {n} envs: {shown}")
        if env_ms[n] is not None:
            out[f"env_step_ms_{n}"] = env_ms[n]
    sizes = [(name, p["layers"], p["embed_dim"], p["heads"]) for name, p in PRESETS.items()]
    sizes += [(f"{lay}x{emb}", lay, emb, h) for lay, emb, h in args.grid]
    fits: dict[tuple[int, str], list[bool]] = {}
    print(f"{'size':<12}{'L':>3}{'envs':>6}{'window ms':>11}{'stream ms':>11}{'ksteps/s':>10}{'/env step':>11}"
          f"{'< 1/3':>7}")
    for name, layers, embed, heads in sizes:
        for seq_len in (1, 8):
            for n in envs:
                reward = reward_model(layers, embed, heads, seq_len)
                window = torch.randn(n, seq_len, LAYOUT.dim)
                stream = reward.stream(n)
                step = torch.randn(n, LAYOUT.dim)
                repeats = 3 if layers * embed >= 512 else 10
                w_ms = ms_per_call(lambda r=reward, w=window: r(w), repeats)
                s_ms = ms_per_call(lambda s=stream, x=step: s.step(x), repeats)
                ratio = None if env_ms[n] is None else s_ms / env_ms[n]
                ok = "n/a" if ratio is None else ("yes" if ratio < 1 / 3 else "no")
                shown = "n/a" if ratio is None else f"{ratio:.2f}"
                print(f"{name:<12}{seq_len:>3}{n:>6}{w_ms:>11.2f}{s_ms:>11.2f}{n / s_ms:>10.1f}{shown:>11}{ok:>7}")
                key = f"{name}_L{seq_len}_{n}"
                out[f"infer_window_ms_{key}"] = w_ms
                out[f"infer_stream_ms_{key}"] = s_ms
                if ratio is not None:
                    out[f"infer_ratio_{key}"] = ratio
                    fits.setdefault((seq_len, name), []).append(ratio < 1 / 3)
    for seq_len in (1, 8):
        good = [name for (length, name), oks in fits.items() if length == seq_len and all(oks)]
        print(f"stream under 1/3 of the env step at {' and '.join(map(str, envs))} envs, seq_len {seq_len}: "
              + (", ".join(good) or "none"))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's own)")
    parser.add_argument("--pairs", type=int, default=500)
    parser.add_argument("--cap-epochs", type=int, default=2, help="epochs per member for paper-size timing")
    parser.add_argument("--full", action="store_true", help="run paper-size fits to the end")
    parser.add_argument("--accuracy-members", type=int, default=3)
    parser.add_argument("--skip-fit", action="store_true")
    parser.add_argument("--skip-accuracy", action="store_true")
    parser.add_argument("--grid", type=lambda s: tuple(int(v) for v in s.split("x")), nargs="*",
                        default=[(1, 32, 4), (2, 64, 4), (4, 64, 8), (6, 64, 8)],
                        help="extra sizes LAYERSxEMBEDxHEADS for the inference table")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    feats, labels = data(args.pairs, seed=1)
    metrics: dict[str, float] = {"threads": torch.get_num_threads()}
    if not args.skip_fit:
        metrics |= bench_fit(args, feats, labels)
    if not args.skip_accuracy:
        metrics |= bench_accuracy(args, feats, labels)
    metrics |= bench_inference(args)
    print(json.dumps({"benchmark": "predictor", "metrics": {k: round(v, 4) for k, v in metrics.items()}}))


if __name__ == "__main__":
    main()
