"""Seconds per PPO iteration with the preference reward and without, side by side in one run.

Three trainers on tasks/plane.toml with the same envs and PPO settings: the PPO baseline (no predictor),
the CPU preset predictor and the paper-size predictor (both non-Markovian, seq_len 8, 3 kept members).
Inference cost does not depend on the weights, so each predictor is fitted for a single epoch on a small
labelled set instead of the full initial fit. Labelling (scripted teacher) and refitting are timed once on
the paper's 500-pair dataset (CPU preset: full fit; paper size: one epoch, extrapolated to the epochs its
early stopping used on the CPU preset) and spread over the relabel interval (100 iterations).

    .venv/bin/python benchmarks/bench_train.py [--envs 512] [--iterations 4]

Goal: CPU preset <= 1.3x the baseline's seconds per iteration; the paper size is reported as measured.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lapp_cli.labels import make_labeller
from lapp_cli.predictor import apply_preset, fit_pairs
from lapp_cli.training.loop import Trainer
from lapp_cli.training.run import _new_run
from lapp_cli.validate import load_task

PLANE = Path(__file__).resolve().parents[1] / "tasks" / "plane.toml"


def make(envs: int, root: str, preference: str | None) -> Trainer:
    sets = [f"sim.num_envs={envs}", f"train.run_dir={root!r}", "preference.background=false",
            "preference.seq_len=8", "preference.keep=3"]
    if preference is None:
        sets.append("preference.enabled=false")
    spec = load_task(PLANE, sets)
    if preference is not None:
        spec.preference = apply_preset(spec.preference, preference)
    return Trainer(spec, _new_run(spec), log=lambda _m: None)


def seed_predictor(trainer: Trainer) -> Any:
    """A real (briefly fitted) predictor of the trainer's size, from a short rollout's pairs."""
    buffer = trainer.buffer
    policy = trainer.runner.alg.get_policy()
    obs = trainer.vecenv.get_observations()
    with torch.inference_mode():
        for _ in range(trainer.spec.prompt.segment_length):
            obs, *_ = trainer.vecenv.step(policy(obs, stochastic_output=True))
    buffer.end_iteration(-1)
    pairs = buffer.sample_pairs(64, iteration=-1)
    pairs = make_labeller(trainer.spec).label(pairs).apply(pairs)
    spec = trainer.spec.preference.model_copy(update={"n_min": 0, "n_max": 1})
    model, _ = fit_pairs(pairs, spec, trainer.spec.state, trainer.spec.observation)
    trainer.pref_listener.set_model(model)
    return pairs


def time_iterations(trainer: Trainer, iterations: int) -> dict[str, float]:
    infos: list[dict[str, Any]] = []
    trainer.on_iteration = infos.append
    trainer._one_iteration(0)  # warm-up, not counted
    infos.clear()
    start = time.perf_counter()
    for it in range(1, iterations + 1):
        trainer._one_iteration(it)
    total = (time.perf_counter() - start) / iterations
    mean = {k: float(np.mean([i[k] for i in infos])) for k in ("collect_s", "update_s", "physics_s",
                                                                 "pref_inference_s")}
    return {"iteration_s": total, **mean}


def refit_seconds(envs: int, root: str, preset: str, full: bool) -> tuple[float, float, int]:
    """(labelling s, fit s, epochs) for 500 pairs of 24 steps, scripted teacher."""
    trainer = make(envs, root, preset)
    pairs = seed_predictor(trainer)
    while len(pairs) < 500:
        pairs = type(pairs).concat([pairs, pairs])
    pairs = pairs.subset(np.arange(500))
    pairs.pair_id = np.arange(500)
    labeller = make_labeller(trainer.spec)
    t0 = time.perf_counter()
    labelled = labeller.label(pairs).apply(pairs)
    t1 = time.perf_counter()
    spec = trainer.spec.preference if full else trainer.spec.preference.model_copy(update={"n_min": 0, "n_max": 1})
    _, report = fit_pairs(labelled, spec, trainer.spec.state, trainer.spec.observation)
    epochs = int(np.mean([m.epochs for m in report.members]))
    trainer.env.close()
    return t1 - t0, report.seconds, epochs


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--envs", type=int, default=512)
    parser.add_argument("--iterations", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(1)
    root = tempfile.mkdtemp(prefix="lapp-bench-train-")
    rows: dict[str, dict[str, float]] = {}
    for name, preset in (("ppo_baseline", None), ("cpu_preset", "cpu"), ("paper_size", "paper")):
        trainer = make(args.envs, root, preset)
        if preset is not None:
            seed_predictor(trainer)
        rows[name] = time_iterations(trainer, args.iterations)
        trainer.env.close()
    label_s, cpu_fit_s, cpu_epochs = refit_seconds(args.envs, root, "cpu", full=True)
    _, paper_epoch_s, _ = refit_seconds(args.envs, root, "paper", full=False)
    paper_fit_s = paper_epoch_s * cpu_epochs  # one epoch measured, times the epochs early stopping used
    relabel = 100
    rows["cpu_preset"]["relabel_per_it_s"] = (label_s + cpu_fit_s) / relabel
    rows["paper_size"]["relabel_per_it_s"] = (label_s + paper_fit_s) / relabel
    rows["ppo_baseline"]["relabel_per_it_s"] = 0.0
    base = rows["ppo_baseline"]["iteration_s"]
    print(f"{args.envs} envs x 24 steps per iteration, torch 1 thread beside MuJoCo's threads")
    print(f"{'setting':<14}{'s/iter':>8}{'ratio':>7}{'physics':>9}{'pref inf':>9}{'PPO upd':>9}{'other':>8}"
          f"{'relabel':>9}{'ratio+relabel':>15}")
    metrics: dict[str, float] = {}
    for name, r in rows.items():
        other = r["iteration_s"] - r["physics_s"] - r["pref_inference_s"] - r["update_s"]
        ratio = r["iteration_s"] / base
        with_relabel = (r["iteration_s"] + r["relabel_per_it_s"]) / base
        print(f"{name:<14}{r['iteration_s']:>8.2f}{ratio:>7.2f}{r['physics_s'] / r['iteration_s']:>9.0%}"
              f"{r['pref_inference_s'] / r['iteration_s']:>9.0%}{r['update_s'] / r['iteration_s']:>9.0%}"
              f"{other / r['iteration_s']:>8.0%}{r['relabel_per_it_s']:>9.3f}{with_relabel:>15.2f}")
        metrics |= {f"{name}_iteration_s": round(r["iteration_s"], 3), f"{name}_ratio": round(ratio, 3),
                    f"{name}_ratio_with_relabel": round(with_relabel, 3)}
    print(f"labelling 500 pairs (scripted): {label_s:.2f} s; refit: cpu preset {cpu_fit_s:.1f} s "
          f"({cpu_epochs} epochs/member), paper size ~{paper_fit_s:.0f} s "
          f"(1 epoch {paper_epoch_s:.1f} s x {cpu_epochs})")
    met = rows["cpu_preset"]["iteration_s"] / base <= 1.3
    print(f"goal cpu preset <= 1.3x baseline: {'met' if met else 'NOT met'}")
    metrics |= {"envs": args.envs, "label_500_s": round(label_s, 3), "cpu_refit_s": round(cpu_fit_s, 2),
                "paper_refit_s_estimate": round(paper_fit_s, 1)}
    print(json.dumps({"benchmark": "train", "metrics": metrics}))


if __name__ == "__main__":
    main()
