"""Refit cost against accuracy on the next round's labels, from a real run's checkpoints.

For each consecutive pair of checkpoints (A, B) of a LAPP run, the predictor is fitted on A's dataset (the
pairs a refit at A would see) and scored on the pairs B's dataset added since A (the policy's next
segments, labelled by the run's teacher): what matters in the loop is how well a refit ranks the segments
it will reward next.  Each ensemble setting (members M, epochs n_min..n_max; the best ``keep`` are kept) is
fitted with several seeds; fit seconds are wall clock with ``--threads`` torch threads, alone on the machine.

    .venv/bin/python benchmarks/bench_refit.py RUN [--checkpoints 150 175 200] [--settings 9:10:30 5:10:30]

Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from lapp_cli.pairs import PairSet
from lapp_cli.predictor import fit_pairs
from lapp_cli.predictor.features import FeatureLayout
from lapp_cli.predictor.fitting import preference_accuracy
from lapp_cli.validate import load_task


def next_round(run: Path, train: int, test: int) -> tuple[PairSet, PairSet]:
    """A's dataset, and the pairs B's dataset holds that A's did not."""
    before = PairSet.load(run / "checkpoints" / f"{train:06d}" / "dataset.npz")
    after = PairSet.load(run / "checkpoints" / f"{test:06d}" / "dataset.npz")
    return before, after.subset(np.flatnonzero(~np.isin(after.pair_id, before.pair_id)))


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("run", type=Path, help="a LAPP run directory with several checkpoints")
    parser.add_argument("--checkpoints", type=int, nargs="+", default=[150, 175, 200])
    parser.add_argument("--settings", nargs="+", default=["9:10:30", "5:10:30", "3:10:30", "9:5:15"],
                        help="MEMBERS:N_MIN:N_MAX")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    spec = load_task(args.run / "spec.toml", from_run=True)
    layout = FeatureLayout.from_spec(spec.state, spec.observation)
    rounds = [next_round(args.run, a, b) for a, b in zip(args.checkpoints, args.checkpoints[1:], strict=False)]
    print(f"{'setting':>10} {'fits':>5} {'fit s (mean)':>13} {'next-round accuracy (mean, range)':>34}")
    metrics: dict[str, float] = {}
    for setting in args.settings:
        members, n_min, n_max = (int(v) for v in setting.split(":"))
        pref = spec.preference.model_copy(update={"ensemble_size": members, "n_min": n_min, "n_max": n_max,
                                                  "keep": min(spec.preference.keep, members)})
        seconds, accuracy = [], []
        for train, test in rounds:
            x = torch.as_tensor(layout.assemble(test.segments), dtype=torch.float32)
            for seed in args.seeds:
                start = time.perf_counter()
                model, _ = fit_pairs(train, pref, spec.state, spec.observation, seed=seed)
                seconds.append(time.perf_counter() - start)
                with torch.no_grad():
                    returns = model.segment_rewards(x.reshape(-1, *x.shape[2:])).sum(-1).reshape(-1, 2)
                accuracy.append(float(preference_accuracy(returns, torch.as_tensor(test.label))))
        mean_s, mean_acc = statistics.mean(seconds), statistics.mean(accuracy)
        print(f"{setting:>10} {len(seconds):>5} {mean_s:>13.1f} {mean_acc:>16.3f} ({min(accuracy):.3f}-"
              f"{max(accuracy):.3f})")
        key = setting.replace(":", "_")
        metrics |= {f"fit_s_{key}": round(mean_s, 2), f"next_round_accuracy_{key}": round(mean_acc, 4)}
    print(json.dumps({"benchmark": "refit", "metrics": metrics}))


if __name__ == "__main__":
    main()
