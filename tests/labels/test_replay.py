"""The replay labeller reproduces saved labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lapp_cli.labels import make_labeller
from lapp_cli.labels.replay import ReplayLabeller
from lapp_cli.labels.scripted import ScriptedLabeller
from lapp_cli.pairs import PairSet
from lapp_cli.spec.models import CriterionSpec, TeacherSpec
from lapp_cli.validate import load_task
from tests.conftest import TASKS
from tests.labels.conftest import DT, tracking_pairs

pytestmark = pytest.mark.unit




# --- noise models -------------------------------------------------------------------------------------


# --- replay -------------------------------------------------------------------------------------------


def test_replay_reproduces_saved_labels(tmp_path: Path) -> None:
    spec = load_task(TASKS / "plane.toml")
    spec.teacher = TeacherSpec(criteria=[CriterionSpec(metric="velocity_error", weight=-1.0)], epsilon=0.2)
    pairs, _ = tracking_pairs(40)
    first = ScriptedLabeller(spec).label(pairs)
    path = first.apply(pairs).save(tmp_path / "labels.npz")
    spec.llm.labeller = f"replay:{path}"
    again = make_labeller(spec).label(pairs)
    np.testing.assert_array_equal(again.label, first.label)
    np.testing.assert_array_equal(again.votes, first.votes)
    assert again.counts.final == first.counts.final
    # pairs the file does not know stay unlabelled; a pair id with other data is refused
    extra = PairSet.new({k: v[[5, 0, 6]] for k, v in pairs.segments.items()}, pair_id=np.array([100, 0, 101]),
                        meta={"dt": DT})
    partial = ReplayLabeller(path).label(extra)
    assert partial.counts.missing == 2 and np.isnan(partial.label[[0, 2]]).all()
    assert partial.label[1] == first.label[0]
    wrong = PairSet.new({k: v[1:2] for k, v in pairs.segments.items()}, pair_id=np.array([0]))
    with pytest.raises(ValueError, match="different"):
        ReplayLabeller(path).label(wrong)
