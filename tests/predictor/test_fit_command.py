"""`lapp fit`: it trains, saves and prints, and imports without torch."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from rich.console import Console

from lapp_cli.predictor import PreferenceReward
from lapp_cli.predictor.fit_command import run_fit
from lapp_cli.predictor.synthetic import labelled_pairs
from lapp_cli.spec.models import PreferenceSpec, TaskInfo, TaskSpec
from lapp_cli.validate import load_task
from tests.conftest import TASKS

torch.set_num_threads(1)


@pytest.mark.integration
def test_fit_command_trains_saves_and_prints(tmp_path) -> None:
    labels = labelled_pairs(60, steps=8, kind="markovian", seed=3)
    labels.label[:5] = np.nan  # dropped pairs
    labels.save(tmp_path / "labels.npz")
    spec = TaskSpec(task=TaskInfo(name="fit-test"),
                    preference=PreferenceSpec(layers=1, embed_dim=16, heads=2, ensemble_size=3, keep=2,
                                              n_min=1, n_max=4, batch_size=32))
    console = Console(record=True, width=120)
    report = run_fit(spec, tmp_path / "labels.npz", None, console)
    text = console.export_text()
    assert "val loss" in text and "validation accuracy of the kept ensemble" in text
    assert report.n_train + report.n_val == 55 and sum(m.kept for m in report.members) == 2
    loaded = PreferenceReward.load(tmp_path / "labels.predictor")
    assert loaded.report.kept == report.kept and loaded.layout.dim == 15


@pytest.mark.unit
def test_fit_command_imports_without_torch() -> None:
    code = "import sys, lapp_cli.predictor.fit_command, lapp_cli.predictor; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def plain() -> tuple[Console, io.StringIO]:
    """A console writing to a pipe-like buffer, as in a CI log."""
    out = io.StringIO()
    return Console(file=out, width=200, force_terminal=False), out


@pytest.mark.integration
def test_lapp_fit_shows_each_members_validation_accuracy(tmp_path: Path) -> None:
    from lapp_cli.predictor.fit_command import run_fit

    spec = load_task(TASKS / "plane.toml", ["preference.layers=1", "preference.embed_dim=16", "preference.heads=2",
                                            "preference.ensemble_size=2", "preference.keep=1", "preference.n_min=1",
                                            "preference.n_max=2"])
    labels = labelled_pairs(30, seed=4).save(tmp_path / "labelled.npz")
    console, out = plain()
    report = run_fit(spec, labels, tmp_path / "fitted", console)
    bars = [line for line in out.getvalue().splitlines() if line.startswith("member ")]
    assert len(bars) == 2, out.getvalue()  # one final line per member off a terminal, no redraws
    for line, member in zip(bars, report.members, strict=True):
        assert f"val acc {member.val_accuracy:.3f}" in line
