"""What a run's preference predictor rewards, in its teacher's own terms.

Scores every segment of a checkpoint's labelled dataset with the teacher's criteria (the run's spec) and
with the checkpoint's predictor, then prints, for each group of segments picked by a criterion threshold,
how many there are, their mean r_p per step and their mean criteria:

    python experiments/predictor_groups.py RUN/checkpoints/000450 \
        --where 'backflip_rotation>90' --where 'flip_overturn>90' --where 'flip_landed>0.1'

``--metric forward_velocity`` adds a library metric as a column to group and fit by.
``--fit cadence,velocity_error,forward_velocity`` adds a least-squares fit of the per-step r_p on those
columns together: what one unit of each is worth per step with the others held fixed (name the ones that
vary: a criterion nearly constant over the dataset, such as upright late in a run, gets a meaningless slope).
"""

from __future__ import annotations

import argparse
import operator
import re
from pathlib import Path

import numpy as np
import torch

from lapp_cli.metrics.library import compute
from lapp_cli.pairs import PairSet
from lapp_cli.predictor.reward import PreferenceReward
from lapp_cli.spec.errors import SpecError
from lapp_cli.validate import load_task

COMPARE = {">": operator.gt, "<": operator.lt, ">=": operator.ge, "<=": operator.le}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path, help="a run's checkpoints/NNNNNN folder")
    parser.add_argument("--where", action="append", default=[], help="CRITERION>VALUE (or <, >=, <=)")
    parser.add_argument("--fit", default="", help="CRITERION,CRITERION: fit r_p per step on these together")
    parser.add_argument("--metric", action="append", default=[],
                        help="a library metric as one more column, for --where and --fit (e.g. forward_velocity)")
    args = parser.parse_args()
    try:  # run folders are shared: a missing or corrupt file is one line, not a traceback
        spec = load_task(args.checkpoint.parent.parent / "spec.toml", from_run=True)
        pairs = PairSet.load(args.checkpoint / "dataset.npz")
        predictor = PreferenceReward.load(args.checkpoint / "predictor")
    except (SpecError, OSError) as exc:
        parser.error(str(exc))
    segments = {name: v.reshape(-1, *v.shape[2:]) for name, v in pairs.segments.items()}  # both halves
    dt = float(pairs.meta.get("dt", spec.sim.policy_dt))
    criteria = {c.name: compute(c.metric, segments, dt, c.params) for c in spec.teacher.criteria}  # ungated
    for name in args.metric:
        try:
            criteria[name] = compute(name, segments, dt)
        except KeyError as exc:  # an unknown metric, or one the segments lack the state for
            parser.error(f"--metric {name!r}: {exc.args[0]}")
    groups = {"all": np.ones(len(segments[next(iter(segments))]), dtype=bool)}
    for where in args.where:
        match = re.fullmatch(r"(\w+)\s*(>=|<=|>|<)\s*(-?[\d.]+)", where)
        if match is None or match[1] not in criteria:
            parser.error(f"--where {where!r}: expected CRITERION>VALUE with one of {', '.join(criteria)}")
        groups[where] = COMPARE[match[2]](criteria[match[1]], float(match[3]))
    fit = [name for name in args.fit.split(",") if name]
    unknown = [name for name in fit if name not in criteria]
    if unknown:
        parser.error(f"--fit {unknown[0]!r}: expected criteria among {', '.join(criteria)}")
    with torch.no_grad():  # the predictor's pass last: a bad argument is refused before it
        reward = predictor.segment_rewards(predictor.features(segments)).numpy().mean(axis=1)
    print(f"{len(reward)} segments of {pairs.segment_length} steps from {args.checkpoint}")
    print(" | ".join(["group", "n", "r_p per step", *criteria]))
    for label, member in groups.items():
        cells = [f"{criteria[name][member].mean():.2f}" if member.any() else "-" for name in criteria]
        mean_reward = f"{reward[member].mean():+.3f}" if member.any() else "-"
        print(" | ".join([label, str(int(member.sum())), mean_reward, *cells]))
    if fit:
        slopes = per_unit(reward, {name: criteria[name] for name in fit})
        print(f"r_p per step per unit, least squares over all segments (r_p std {reward.std():.3f}): "
              + ", ".join(f"{name} {c:+.4f}" for name, c in slopes.items()))


def per_unit(reward: np.ndarray, criteria: dict[str, np.ndarray]) -> dict[str, float]:
    """Least-squares slopes of ``reward`` on the criteria together, with an intercept."""
    design = np.column_stack([np.ones(len(reward)), *criteria.values()])
    coef = np.linalg.lstsq(design, reward, rcond=None)[0]
    return {name: float(c) for name, c in zip(criteria, coef[1:], strict=True)}


if __name__ == "__main__":
    main()
