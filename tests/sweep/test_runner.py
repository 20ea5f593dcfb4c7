"""The sweep runner: the budget is shared so its sum never exceeds the total."""

from __future__ import annotations

from pathlib import Path

import pytest

from lapp_cli.sweep.runner import cost_share, schedule
from lapp_cli.sweep.spec import load_sweep
from lapp_cli.sweep.trials import SweepDir, Trial, expand
from tests.conftest import tiny_sweep

pytestmark = pytest.mark.unit


def test_the_sweep_budget_is_shared_so_its_sum_never_exceeds_the_total(tmp_path: Path) -> None:
    assert cost_share(10.0, committed=4.0, waiting=3) == 2.0
    assert cost_share(1.0, committed=3.0, waiting=2) == 0.0
    path = tiny_sweep(tmp_path, "a = []\nb = []", seeds="[0, 1, 2]", extra="max_cost_usd = 6.0")
    spec = load_sweep(path)
    sweep = SweepDir(tmp_path / "sweep")
    trials = sweep.create(path.read_text(), expand(spec))
    running: dict[int, float] = {}
    caps: list[float] = []

    def submit(trial: Trial, cap: float | None) -> int:
        assert cap is not None
        caps.append(cap)
        running[len(caps)] = cap
        assert sum(running.values()) <= 6.0 + 1e-9  # never more promised at once than the sweep has
        return len(caps)

    def wait(handles: list[int]) -> tuple[int, dict]:
        handle = handles[0]
        running.pop(handle)
        return handle, {"id": str(handle), "state": "evaluated", "error": None}

    results = schedule(spec, sweep, trials, 2, submit, wait, lambda _r: None)
    assert len(results) == 6 and caps[0] == 1.0 and caps[1] == 1.0  # six trials, two at once
    assert caps[2] == pytest.approx(5.0 / 4)  # the first finished without spending: its share is shared out
