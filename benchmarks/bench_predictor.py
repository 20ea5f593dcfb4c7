"""Preference predictor: fit time (batched ensemble vs one member at a time), validation accuracy of the
paper size and the CPU preset, inference cost in the rollout against one MuJoCo env step.

Data: synthetic labelled pairs (``lapp_cli.predictor.synthetic``, hidden touch-down preference: needs
history), 24-step segments, the default 15 predictor inputs.

    .venv/bin/python benchmarks/bench_predictor.py [--threads 1] [--cap-epochs 2] [--full]

Paper-size fits take tens of minutes on 2 CPU cores, so by default the timing fits run ``--cap-epochs``
epochs per member and the full fit time is extrapolated from the measured seconds per member-epoch
(labelled "extrapolated"); ``--full`` runs them to the end instead.  The accuracy section trains both
sizes to the end with ``--accuracy-members`` members (paper size: ~20 min of the ~45 min a default run
takes on 2 shared cores; ``--skip-accuracy`` leaves it out).

Attention section (``bench_attention``): the paper's "window" network against the fast "banded" one, side by
side at seq_len 8 -- rollout ms per step (512 envs), fit seconds per member-epoch, and accuracy on real
scripted-teacher labels of a MuJoCo rollout of tasks/cadence_high.toml (~7 min; ``--skip-attention``):

    .venv/bin/python benchmarks/bench_predictor.py --only-attention --threads 2

Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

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


def reward_model(layers: int, embed: int, heads: int, seq_len: int, members: int = 3,
                 attention: str = "banded") -> PreferenceReward:
    cfg = NetConfig("transformer", LAYOUT.dim, seq_len, layers, embed, heads, attention=attention)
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


# ---------------------------------------------------------------- window vs banded attention (seq_len 8)

ATTENTIONS = ("banded", "window")
HISTORY_TASK = Path(__file__).resolve().parents[1] / "tasks" / "cadence_high.toml"
STREAM_ENVS = 512


def attention_inference() -> dict[str, float]:
    """ms per policy step of ``RewardStream.step`` (3 kept members, seq_len 8), both attentions per preset."""
    out: dict[str, float] = {}
    env_ms = env_step_ms(STREAM_ENVS)
    if env_ms is not None:
        out[f"attn_env_step_ms_{STREAM_ENVS}"] = env_ms
    shown = "n/a" if env_ms is None else f"{env_ms:.1f} ms"
    print(f"\n## attention: rollout inference, {STREAM_ENVS} envs, seq_len 8, 3 kept members "
          f"(ms per policy step of RewardStream.step; MuJoCo env step: {shown})")
    print(f"{'preset':<8}{'banded ms':>11}{'window ms':>11}{'window/banded':>15}{'banded/env':>12}{'window/env':>12}")
    for name, p in PRESETS.items():
        ms = {att: stream_ms(p["layers"], p["embed_dim"], p["heads"], att) for att in ATTENTIONS}
        per_env = [("n/a" if env_ms is None else f"{ms[att] / env_ms:.2f}") for att in ATTENTIONS]
        ratio = ms["window"] / ms["banded"]
        print(f"{name:<8}{ms['banded']:>11.2f}{ms['window']:>11.2f}{ratio:>15.2f}{per_env[0]:>12}{per_env[1]:>12}")
        out |= {f"attn_infer_{name}_{att}_ms_{STREAM_ENVS}": ms[att] for att in ATTENTIONS}
        out[f"attn_infer_{name}_ratio"] = ratio
    return out


def stream_ms(layers: int, embed: int, heads: int, attention: str) -> float:
    reward = reward_model(layers, embed, heads, 8, attention=attention)
    stream = reward.stream(STREAM_ENVS)
    step = torch.randn(STREAM_ENVS, LAYOUT.dim)
    for _ in range(8):  # fill the history: steady state
        stream.step(step)
    return ms_per_call(lambda: stream.step(step), 3 if layers * embed >= 512 else 10, rounds=5)


def attention_fit_cost(args: argparse.Namespace) -> dict[str, float]:
    """Seconds per member-epoch, both attentions on the same synthetic pairs: a few capped epochs each."""
    feats, labels = data(args.pairs, seed=1)
    runs = {"cpu": (2, 5), "paper": (1, args.cap_epochs)}  # preset -> (members, epochs per member)
    print(f"\n## attention: fit cost, {len(labels)} synthetic pairs x 24 steps, seq_len 8, one member at a time")
    print(f"{'preset':<8}{'members x epochs':>18}{'banded s/m-ep':>15}{'window s/m-ep':>15}{'window/banded':>15}")
    out: dict[str, float] = {}
    for name, (members, epochs) in runs.items():
        per = {}
        for att in ATTENTIONS:
            spec = apply_preset(PreferenceSpec(seq_len=8, attention=att, ensemble_size=members, keep=1,
                                               n_min=epochs, n_max=epochs), name)
            _, report, seconds = timed_fit(spec, feats, labels, 1)
            per[att] = seconds / sum(m.epochs for m in report.members)
            out[f"attn_fit_{name}_{att}_s_per_member_epoch"] = per[att]
        out[f"attn_fit_{name}_ratio"] = per["window"] / per["banded"]
        print(f"{name:<8}{f'{members} x {epochs}':>18}{per['banded']:>15.3f}{per['window']:>15.3f}"
              f"{out[f'attn_fit_{name}_ratio']:>15.2f}")
    return out


def rollout_actions(num_envs: int, num_actions: int, seed: int):
    """Open-loop actions per step k: per-env frequency (0.5-3.5 Hz) and amplitude, per-joint phase, plus
    noise, so gaits and cadences differ between envs (target = default pose + action_scale * action)."""
    g = torch.Generator().manual_seed(seed)
    freq = 0.5 + 3.0 * torch.rand(num_envs, 1, generator=g)
    amp = 0.2 + 1.3 * torch.rand(num_envs, 1, generator=g)
    phase = 2 * np.pi * torch.rand(num_envs, num_actions, generator=g)

    def actions(t: float) -> torch.Tensor:
        noise = 0.3 * torch.randn(num_envs, num_actions, generator=g)
        return amp * torch.sin(2 * np.pi * freq * t + phase) + noise
    return actions


def teacher_pairs(n_pairs: int, seed: int, num_envs: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Predictor features (P, 2, 24, D) and scripted-teacher labels of pairs from a MuJoCo rollout of the
    cadence task (seed ``seed``), captured as training does (``SegmentListener``, one iteration = 24 steps)."""
    from lapp_cli.env import TaskEnv
    from lapp_cli.labels.scripted import ScriptedLabeller
    from lapp_cli.segments import buffer_for
    from lapp_cli.training.preference import SegmentListener
    from lapp_cli.validate import load_task

    spec = load_task(HISTORY_TASK, [f"sim.num_envs={num_envs}", f"sim.seed={seed}"])
    env = TaskEnv(spec, obs_noise=False)
    buffer = buffer_for(spec)
    env.listeners.append(SegmentListener(buffer))  # records each step before the env resets finished envs
    actions = rollout_actions(env.num_envs, env.num_actions, seed)
    steps = buffer.T
    for it in range(-(-2 * n_pairs // num_envs) + 2):  # enough segments for pairs with no segment twice
        for k in range(steps):
            env.step(actions((it * steps + k) * env.dt))
        buffer.end_iteration(it)
    env.close()
    pairs = buffer.sample_pairs(n_pairs, "full_process")
    pairs = ScriptedLabeller(spec).label(pairs).apply(pairs)
    layout = FeatureLayout.from_spec(spec.state, spec.observation, env.schema)
    return layout.assemble(pairs.segments), pairs.label


def labelled_accuracy(reward: PreferenceReward, feats: np.ndarray, labels: np.ndarray) -> float:
    """Share of decided pairs (label 0 or 1) where the predicted returns order the pair as the label does."""
    pred = reward.segment_rewards(feats.reshape(-1, *feats.shape[2:])).sum(-1).numpy().reshape(-1, 2)
    decided = (labels == 0) | (labels == 1)
    return float(((pred[:, 1] > pred[:, 0]) == (labels == 1))[decided].mean())


def attention_accuracy(args: argparse.Namespace) -> dict[str, float]:
    """cpu preset, both attentions, fitted on scripted-teacher labels of a MuJoCo rollout, ``--attention-seeds``
    fit seeds each; validation accuracy and accuracy on pairs of a second rollout (another sim seed)."""
    start = time.perf_counter()
    feats, labels = teacher_pairs(args.attention_pairs, seed=1)
    held_feats, held_labels = teacher_pairs(args.attention_held_out, seed=2)
    n_min, n_max = args.attention_epochs
    m = args.attention_members
    print(f"\n## attention: accuracy on scripted-teacher labels ({HISTORY_TASK.name}, MuJoCo, open-loop varied "
          f"gaits; rollouts {time.perf_counter() - start:.0f} s)")
    print(f"fit: {len(labels)} pairs (first preferred: {int((labels == 0).sum())}), cpu preset, M = {m}, "
          f"keep {m}, n_min {n_min}, n_max {n_max}; held-out: {len(held_labels)} pairs of another rollout seed")
    print(f"{'attention':<11}{'seed':>5}{'epochs':>10}{'seconds':>9}{'val acc':>9}{'held-out':>10}")
    out: dict[str, float] = {}
    for att in ATTENTIONS:
        spec = apply_preset(PreferenceSpec(seq_len=8, attention=att, ensemble_size=m, keep=m, n_min=n_min,
                                           n_max=n_max), "cpu")
        vals, helds = [], []
        for seed in range(1, args.attention_seeds + 1):
            t = time.perf_counter()
            reward, report = fit_ensemble(feats, labels, spec, seed=seed)
            vals.append(report.val_accuracy)
            helds.append(labelled_accuracy(reward, held_feats, held_labels))
            epochs = "/".join(str(x.epochs) for x in report.members)
            print(f"{att:<11}{seed:>5}{epochs:>10}{time.perf_counter() - t:>9.1f}{vals[-1]:>9.3f}{helds[-1]:>10.3f}")
            out[f"attn_acc_{att}_val_seed{seed}"] = vals[-1]
            out[f"attn_acc_{att}_heldout_seed{seed}"] = helds[-1]
        out[f"attn_acc_{att}_val_mean"] = float(np.mean(vals))
        out[f"attn_acc_{att}_heldout_mean"] = float(np.mean(helds))
        print(f"{att:<11}{'mean':>5}{'':>10}{'':>9}{np.mean(vals):>9.3f}{np.mean(helds):>10.3f}")
    return out


def bench_attention(args: argparse.Namespace) -> dict[str, float]:
    """The paper's window network against the banded one, side by side: inference, fit cost, accuracy."""
    start, load = time.perf_counter(), os.getloadavg()[0]
    out = attention_inference() | attention_fit_cost(args) | attention_accuracy(args)
    out["attn_section_s"] = time.perf_counter() - start
    print(f"attention section: {out['attn_section_s'] / 60:.1f} min; 1-min load average {load:.1f} at the "
          f"start, {os.getloadavg()[0]:.1f} at the end ({os.cpu_count()} cores: above that the CPU was shared)")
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
    parser.add_argument("--skip-attention", action="store_true", help="leave out window vs banded")
    parser.add_argument("--only-attention", action="store_true", help="run the window vs banded section alone")
    parser.add_argument("--attention-pairs", type=int, default=440, help="teacher-labelled pairs to fit on")
    parser.add_argument("--attention-held-out", type=int, default=500, help="held-out teacher-labelled pairs")
    parser.add_argument("--attention-seeds", type=int, default=3, help="fit seeds per attention")
    parser.add_argument("--attention-members", type=int, default=1, help="ensemble size (all kept)")
    parser.add_argument("--attention-epochs", type=int, nargs=2, default=[30, 90], metavar=("N_MIN", "N_MAX"),
                        help="epoch bounds of the accuracy fits (the paper's; its alpha rule in between)")
    parser.add_argument("--grid", type=lambda s: tuple(int(v) for v in s.split("x")), nargs="*",
                        default=[(1, 32, 4), (2, 64, 4), (4, 64, 8), (6, 64, 8)],
                        help="extra sizes LAYERSxEMBEDxHEADS for the inference table")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    metrics: dict[str, float] = {"threads": torch.get_num_threads()}
    if not args.only_attention:
        feats, labels = data(args.pairs, seed=1)
        if not args.skip_fit:
            metrics |= bench_fit(args, feats, labels)
        if not args.skip_accuracy:
            metrics |= bench_accuracy(args, feats, labels)
        metrics |= bench_inference(args)
    if not args.skip_attention:
        metrics |= bench_attention(args)
    print(json.dumps({"benchmark": "predictor", "metrics": {k: round(v, 4) for k, v in metrics.items()}}))


if __name__ == "__main__":
    main()
