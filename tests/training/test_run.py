"""A warm start from a run whose newest checkpoint is damaged: the newest complete one, said (issue 41)."""

from __future__ import annotations

import io
import shutil
from pathlib import Path

import pytest
from rich.console import Console

from lapp_cli.training.loop import Trainer
from lapp_cli.training.run import _new_run, resolve_init_source
from lapp_cli.training.rundir import RunDir
from lapp_cli.validate import load_task
from tests.conftest import SMALL, TASKS

pytestmark = pytest.mark.e2e  # a real 4-iteration training run


def test_init_from_latest_skips_a_damaged_newest_checkpoint_and_says_which_it_used(tmp_path: Path) -> None:
    source_spec = load_task(TASKS / "plane.toml", [*SMALL, "train.iterations=4",
                                                   f"train.run_dir={str(tmp_path / 'runs')!r}"])
    trainer = Trainer(source_spec, _new_run(source_spec), log=lambda _msg: None)
    trainer.train()
    copy = tmp_path / "shared" / trainer.run.path.name
    shutil.copytree(trainer.run.path, copy)
    (RunDir(copy).checkpoints / "000004" / "meta.json").write_text("{not json", encoding="utf-8")

    spec = load_task(TASKS / "plane.toml", [*SMALL, f"train.init_from={str(copy)!r}"])
    out = io.StringIO()
    recorded = resolve_init_source(spec, Console(file=out, width=200))

    assert recorded == f"{copy.resolve()}:2"
    said = out.getvalue()
    assert "note:" in said and "using checkpoint 000002" in said and "000004 (meta.json is damaged)" in said, said
