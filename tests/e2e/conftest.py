"""Trained runs more than one end-to-end file reads: made once per session (the tests that use them share an
xdist group, so one worker trains them)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from lapp_cli.training.loop import Trainer
from lapp_cli.training.run import _new_run
from lapp_cli.training.rundir import RunDir
from lapp_cli.validate import load_task
from tests.conftest import SMALL, TASKS

# Short episodes keep every rollout quick; normalisation on, so the export must carry it.
EVAL_TINY = [*SMALL, "train.iterations=2", "train.save_interval=1", "sim.episode_length_s=1.0",
             "ppo.empirical_normalization=true"]
EVAL_RUNS = "eval_runs"  # the xdist group of the tests that read `runs` or `lapp_run`


def train(root: Path, *extra: str) -> RunDir:
    torch.set_num_threads(1)
    spec = load_task(TASKS / "plane.toml", [*EVAL_TINY, f"train.run_dir={str(root)!r}", *extra])
    trainer = Trainer(spec, _new_run(spec), log=lambda _msg: None)
    trainer.train()
    return trainer.run


@pytest.fixture(scope="session")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunDir, RunDir]:
    """A 2-iteration LAPP run and a PPO baseline (checkpoints 1 and 2 each)."""
    root = tmp_path_factory.mktemp("evalruns")
    return train(root), train(root, "preference.enabled=false", "sim.seed=1")


@pytest.fixture(scope="session")
def lapp_run(runs: tuple[RunDir, RunDir]) -> RunDir:
    return runs[0]


def error_line_without(err: str, secret: str, *needles: str) -> str:
    """``err`` is one ``error:`` line holding every needle, with no traceback and without ``secret``."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err and secret not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]
