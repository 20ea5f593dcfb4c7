"""A task's own plug-in file: its metrics and reward terms registered by name; broken files one line each."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from lapp_cli.labels import LABELLERS
from lapp_cli.metrics import METRICS
from lapp_cli.metrics.library import compute
from lapp_cli.plugins import load_task_plugins
from lapp_cli.rewards import REWARD_TERMS
from lapp_cli.segments import PAIR_SELECTORS, SegmentBuffer
from lapp_cli.spec.errors import SpecError
from tests.conftest import GAIT_TERMS

pytestmark = pytest.mark.unit


T = 8


@pytest.fixture
def registries() -> Iterator[None]:
    """Whatever a test registers in-process is gone afterwards."""
    saved = [(r, dict(r._entries), r._plugins_loaded) for r in (METRICS, REWARD_TERMS, LABELLERS, PAIR_SELECTORS)]
    yield
    for registry, entries, loaded in saved:
        registry._entries, registry._plugins_loaded = entries, loaded


def contact_buffer() -> SegmentBuffer:
    """Four envs over one iteration: env e has its feet off the ground for its first 2e steps."""
    buf = SegmentBuffer(["feet_contacts", "env"], 4, T, dt=0.02, seed=0)
    for step in range(T):
        contacts = np.array([[float(step >= 2 * e)] * 4 for e in range(4)])
        buf.record({"feet_contacts": contacts, "env": np.arange(4.0)[:, None]})
    buf.end_iteration(0)
    return buf


# --- (a) a task's own plug-in file ---------------------------------------------------------------------


def test_task_plugin_file_adds_a_metric_and_a_reward_term(tmp_path: Path, registries: None) -> None:
    import torch

    (tmp_path / "gait_terms.py").write_text(GAIT_TERMS)
    task = tmp_path / "gait.toml"
    assert load_task_plugins(["gait_terms.py"], task) == [(tmp_path / "gait_terms.py").resolve()]
    load_task_plugins([str(tmp_path / "gait_terms.py")], task)  # imported once: no "already defined"
    assert "feet_air_ratio" in METRICS and "air_ratio_reward" in REWARD_TERMS
    entry = METRICS.get("feet_air_ratio")
    assert entry.params == {"foot": "mean"} and entry.requires == ("feet_contacts",)
    assert str(tmp_path / "gait_terms.py") in entry.source and "feet_air_ratio" in list(METRICS)

    pairs = contact_buffer().sample_pairs(2)  # the scripted teacher's machinery: a real batch of pairs
    first = {k: v[:, 0] for k, v in pairs.segments.items()}
    env = first["env"][:, 0, 0].astype(int)
    np.testing.assert_allclose(compute("feet_air_ratio", first, 0.02), 2 * env / T)
    np.testing.assert_allclose(compute("feet_air_ratio", first, 0.02, {"foot": "RL"}), 2 * env / T)
    with pytest.raises(ValueError, match="no parameter 'feets'"):
        compute("feet_air_ratio", first, 0.02, {"feets": "RL"})

    term = REWARD_TERMS.get("air_ratio_reward")
    state = {"feet_contacts": torch.tensor([[1.0, 1.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]])}
    assert term.fn(state, **term.resolve_params({})).tolist() == [1.0, 0.5]


def test_broken_task_plugin_files_are_one_line_each(tmp_path: Path, registries: None) -> None:
    (tmp_path / "bug.py").write_text("import numpy\n\nx = undefined_name\n")
    (tmp_path / "syntax.py").write_text("def f(:\n")
    (tmp_path / "dup.py").write_text("from lapp_cli.metrics import METRICS\n\n@METRICS.register()\n"
                                     "def cadence(seg, dt):\n    return 0\n")
    (tmp_path / "notes.txt").write_text("")
    task = tmp_path / "t.toml"
    with pytest.raises(SpecError) as info:
        load_task_plugins(["bug.py", "syntax.py", "dup.py", "missing.py", "notes.txt"], task)
    lines = info.value.lines()
    assert len(lines) == 5 and all("\n" not in line for line in lines)
    assert lines[0] == f"{task}: task.plugins[0]: bug.py: cannot import (line 3): NameError: name " \
                       "'undefined_name' is not defined"
    assert lines[1].startswith(f"{task}: task.plugins[1]: syntax.py: cannot import (line 1): SyntaxError")
    assert lines[2] == (f"{task}: task.plugins[2]: dup.py: metric 'cadence' is already defined by lapp "
                        "(lapp_cli.metrics.library)")
    assert "task.plugins[3]: plug-in file 'missing.py' not found" in lines[3]
    assert "task.plugins[4]: expected a Python file (.py)" in lines[4]
    assert METRICS.get("cadence").source == "lapp (lapp_cli.metrics.library)"  # the built-in stays
