"""`lapp sweep --only`: settings, seeds and trial ids by name."""

from __future__ import annotations

from pathlib import Path

import pytest

from lapp_cli.sweep.spec import load_sweep
from lapp_cli.sweep.trials import expand
from tests.conftest import sweep_file

pytestmark = pytest.mark.unit


def test_only_refuses_a_name_that_is_both_a_task_and_a_setting(tmp_path: Path) -> None:
    from lapp_cli.spec import SpecError
    from lapp_cli.sweep.commands import select

    trials = expand(load_sweep(sweep_file(tmp_path, """
        [sweep]
        tasks = ["plane", "bounding"]
        [settings]
        plane = []
        ppo = ["preference.enabled=false"]
        """)))
    assert [t.id for t in select(trials, "bounding,ppo")] == [f"bounding-ppo-s{k}" for k in range(3)]
    with pytest.raises(SpecError, match="both a setting and a task"):
        select(trials, "plane")
