"""Labelling cost and speed, one run.

1. Tokens per labelled pair, compact vs verbose serialisation of the same 100 plane-task pairs (gpt-4o-mini
   tokenizer, litellm's offline counter). Goal: compact <= 0.5 x verbose.
2. Wall time to label 100 pairs (20 prompts x 15 samples) with the litellm labeller against the loopback
   OpenAI-compatible server answering each request after 0.5 s. Goal: <= 5 s. Also shown: one call per
   sample instead of n (300 requests), and the cached rerun.

3. The bill of a 5000-iteration plane run with gpt-4o-mini (litellm's offline price map, 15 samples in one
   call with n) under several schedules and cost levers: the paper's schedule, `tasks/plane.toml`'s, more
   pairs per prompt, a third of the pairs (what active selection has to make up for), a decaying query
   schedule, and a provider prompt cache on the system message (billed at the cached-input price from 1024
   prompt tokens). Goal (issue 17): a setting at or under $0.30. What each setting does to behaviour is
   measured by training, not here.

The segments are synthetic walking clips (a trot, smooth velocities with noise), built the same way for
both serialisations.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from lapp_cli.labels import make_labeller
from lapp_cli.labels.commands import estimate_bill
from lapp_cli.labels.loopback import LoopbackServer
from lapp_cli.pairs import PairSet
from lapp_cli.prompts import PromptBuilder, Style, count_tokens
from lapp_cli.spec import TaskSpec
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task

GO2_STATE = schema_for("go2")  # the legged family's state schema, as the Go2 has it

ROOT = Path(__file__).resolve().parents[1]
PAIRS, T, DT, LATENCY = 100, 24, 0.02, 0.5


def walking_pairs(spec: TaskSpec, n: int, seed: int = 0) -> PairSet:
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    segs: dict[str, np.ndarray] = {}
    names = [v.name for v in spec.state.llm] + ["projected_gravity", "feet_slip_speed"]
    for name in names:
        shape = GO2_STATE.describe(name).shape
        x = np.zeros((n, 2, T, *shape))
        if name == "command":
            x[..., 0] = np.round(rng.uniform(0, 2.2, (n, 2, 1)), 1)
        elif name == "base_lin_vel":
            x[..., 0] = rng.uniform(0, 2, (n, 2, 1)) + rng.normal(0, 0.1, (n, 2, T))
            x[..., 1:] = rng.normal(0, 0.08, (n, 2, T, 2))
        elif name == "feet_contacts":
            period = rng.integers(6, 14, (n, 2, 1))
            phase = (np.arange(T) // (period // 2)) % 2
            x[..., 0] = x[..., 3] = phase
            x[..., 1] = x[..., 2] = 1 - phase
        elif name == "base_height":
            x[..., 0] = 0.32 + 0.02 * np.sin(2 * np.pi * 3 * t) + rng.normal(0, 0.01, (n, 2, T))
        elif name == "projected_gravity":
            x[..., 2] = -1.0
        elif name == "base_rpy":
            x[..., :2] = rng.normal(0, 0.05, (n, 2, T, 2))
            x[..., 2] = rng.uniform(-np.pi, np.pi, (n, 2, 1)) + np.cumsum(rng.normal(0, 0.01, (n, 2, T)), axis=-1)
        elif name == "base_ang_vel":
            x[:] = rng.normal(0, 0.3, x.shape) + 0.4 * np.sin(2 * np.pi * 2.5 * t)[None, None, :, None]
        segs[name] = x
    return PairSet.new(segs, meta={"dt": DT})


def tokens_per_pair(spec: TaskSpec, pairs: PairSet, style: Style) -> float:
    prompts = PromptBuilder(spec, style=style).prompts(pairs)
    return sum(count_tokens("gpt-4o-mini", p.messages) for p in prompts) / len(pairs)


def timed_label(spec: TaskSpec, pairs: PairSet, **llm: Any) -> tuple[float, int, int]:
    labeller = make_labeller(spec.model_copy(update={"llm": spec.llm.model_copy(update=llm)}))
    start = time.perf_counter()
    batch = labeller.label(pairs)
    elapsed = time.perf_counter() - start
    assert not np.isnan(batch.label).all(), "the loopback labelling failed"
    return elapsed, batch.counts.requests, batch.counts.cache_hits


BILL_ITERATIONS = 5000
# (name, overrides of tasks/plane.toml): each a schedule or a cost lever, one change at a time
BILLS = [
    ("paper's schedule (500 initial, 1 pair per iteration)", ["task.profile='paper'"]),
    ("tasks/plane.toml (300 initial, 10 pairs per iteration)", []),
    ("  10 pairs per prompt", ["prompt.pairs_per_prompt=10"]),
    ("  20 pairs per prompt", ["prompt.pairs_per_prompt=20"]),
    ("  a third of the pairs (3 per iteration, chosen from 4x)",
     ["preference.pairs_per_iteration=3", "preference.queries.rule='disagreement'", "preference.queries.candidates=4"]),
    ("  decaying x0.9 per round to 1 per iteration", ["preference.queries.decay=0.9"]),
    ("  a third, decaying x0.9, 10 pairs per prompt",
     ["preference.pairs_per_iteration=3", "preference.queries.rule='disagreement'",
      "preference.queries.candidates=4", "preference.queries.decay=0.9", "prompt.pairs_per_prompt=10"]),
    ("  a third, decaying x0.8 to none (no questions after 180 it)",
     ["preference.pairs_per_iteration=3", "preference.queries.rule='disagreement'",
      "preference.queries.candidates=4", "preference.queries.decay=0.8",
      "preference.queries.min_pairs_per_iteration=0", "prompt.pairs_per_prompt=10"]),
]


def bills(pairs: PairSet) -> list[dict[str, Any]]:
    rows = []
    for name, overrides in BILLS:
        spec = load_task(ROOT / "tasks" / "plane.toml", [*overrides, f"train.iterations={BILL_ITERATIONS}"])
        bill = estimate_bill(spec, pairs)
        rows.append({"name": name, **{k: bill[k] for k in ("run_pairs", "run_prompts", "tokens_per_prompt",
                                                              "system_tokens", "tokens_per_pair", "run_cost_expected",
                                                              "run_cost_cached_prefix", "prefix_cacheable")}})
    return rows


def main() -> None:
    spec = load_task(ROOT / "tasks" / "plane.toml")
    pairs = walking_pairs(spec, PAIRS)
    compact, verbose = tokens_per_pair(spec, pairs, "compact"), tokens_per_pair(spec, pairs, "verbose")
    ratio = compact / verbose

    with LoopbackServer(latency=LATENCY) as server, tempfile.TemporaryDirectory() as cache:
        os.environ.setdefault("LAPP_BENCH_KEY", "sk-loopback")  # the loopback server accepts any key
        common = {"labeller": "openai/test-model", "api_base": server.url, "api_key_env": "LAPP_BENCH_KEY",
                  "price_input_per_mtok": 0.15, "price_output_per_mtok": 0.6, "samples": 15}
        # warm-up: litellm import, tokenizer load, first connection (not part of the timings)
        timed_label(spec, pairs.subset(np.arange(5)), **common, cache=f"{cache}/warm")
        with_n, n_requests, _ = timed_label(spec, pairs, **common, cache=f"{cache}/n")
        rerun, _, hits = timed_label(spec, pairs, **common, cache=f"{cache}/n")
        repeated, r_requests, _ = timed_label(spec, pairs, **common, cache=f"{cache}/repeat", use_n=False,
                                              concurrency=64)

    print(f"{'measure':<58}{'value':>12}")
    rows = [("tokens per labelled pair, compact", f"{compact:.0f}"),
            ("tokens per labelled pair, verbose (3 decimals, arrays)", f"{verbose:.0f}"),
            ("compact / verbose", f"{ratio:.3f}"),
            (f"label {PAIRS} pairs, 15 samples, n per call ({n_requests} requests), s", f"{with_n:.2f}"),
            (f"same, rerun from the cache ({hits} cached replies), s", f"{rerun:.2f}"),
            (f"same, one call per sample ({r_requests} requests, concurrency 64), s", f"{repeated:.2f}")]
    for name, value in rows:
        print(f"{name:<58}{value:>12}")
    print(f"goal compact <= 0.5 x verbose -> {'met' if ratio <= 0.5 else 'NOT met'}; "
          f"goal {PAIRS} pairs in <= 5 s at {LATENCY} s per response -> {'met' if with_n <= 5 else 'NOT met'}")
    rows = bills(pairs)
    print(f"\nbill of a {BILL_ITERATIONS}-iteration plane run, gpt-4o-mini, 15 samples per prompt (one call with n)")
    print(f"{'schedule or lever':<58}{'pairs':>8}{'prompts':>9}{'tok/prompt':>11}{'system':>8}{'$':>8}"
          f"{'$ cached':>10}")
    for r in rows:
        cached = f"{r['run_cost_cached_prefix']:.2f}" + ("" if r["prefix_cacheable"] else "*")
        print(f"{r['name']:<58}{r['run_pairs']:>8}{r['run_prompts']:>9}{r['tokens_per_prompt']:>11}"
              f"{r['system_tokens']:>8}{r['run_cost_expected']:>8.2f}{cached:>10}")
    print("* no saving: the system message is under the 1024 tokens a provider cache needs")
    best = min(min(r["run_cost_expected"], r["run_cost_cached_prefix"]) for r in rows)
    print(f"goal a setting <= $0.30 per {BILL_ITERATIONS} iterations -> {'met' if best <= 0.30 else 'NOT met'} "
          f"(cheapest ${best:.2f}; its behaviour is measured by training runs, docs/experiments/labelling-budget.md)")
    print(json.dumps({"benchmark": "labelling", "metrics": {
        "tokens_per_pair_compact": round(compact, 1), "tokens_per_pair_verbose": round(verbose, 1),
        "compact_over_verbose": round(ratio, 3), "label_100_pairs_s": round(with_n, 3),
        "label_100_pairs_requests": n_requests, "cached_rerun_s": round(rerun, 3),
        "label_100_pairs_one_call_per_sample_s": round(repeated, 3),
        "goal_compact_le_half": ratio <= 0.5, "goal_label_le_5_s": with_n <= 5.0,
        **{f"bill_{i}_usd": round(r["run_cost_expected"], 4) for i, r in enumerate(rows)},
        **{f"bill_{i}_cached_usd": round(r["run_cost_cached_prefix"], 4) for i, r in enumerate(rows)},
        **{f"bill_{i}_pairs": r["run_pairs"] for i, r in enumerate(rows)},
        "bill_cheapest_usd": round(best, 4), "goal_bill_le_030": best <= 0.30}}))


if __name__ == "__main__":
    main()
