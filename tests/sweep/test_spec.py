"""Sweep files: every shipped experiment is a valid sweep."""

from __future__ import annotations

from pathlib import Path

import pytest

from lapp_cli.sweep.commands import check_trials
from lapp_cli.sweep.spec import load_sweep
from lapp_cli.sweep.trials import expand
from tests.conftest import ROOT

pytestmark = pytest.mark.unit


EXPERIMENTS = sorted((ROOT / "experiments").glob("*.toml"))


@pytest.mark.parametrize("path", EXPERIMENTS, ids=[p.stem for p in EXPERIMENTS])
def test_every_shipped_experiment_is_a_valid_sweep(path: Path) -> None:
    spec = load_sweep(path)
    trials = expand(spec)
    cells = sum(len(s.tasks or spec.sweep.tasks) for s in spec.settings.values())  # a setting may name its tasks
    assert len(trials) == cells * len(spec.sweep.seeds) >= 6
    check_trials(spec, trials, path)  # every task and override resolves
