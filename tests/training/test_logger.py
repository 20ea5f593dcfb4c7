"""``train.logger``: TensorBoard by default, or W&B through rsl_rl's own writer, here in W&B's offline mode.

The offline run is read back from the transaction log wandb writes (``run-<id>.wandb``): LevelDB-log records
of wandb's own ``Record`` protobuf.  Nothing here reaches the network (WANDB_MODE=offline, no API key) and
every wandb process is gone when a test ends.
"""

from __future__ import annotations

import json
import math
import os
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from lapp_cli.spec import SpecError
from lapp_cli.training.logger import RunLogger
from lapp_cli.validate import load_task
from tests.conftest import LAPP, SMALL, TASKS, lapp_in_process

BLOCK = 32768  # the LevelDB log format's block; each record chunk has a 7-byte header


def wandb_records(run_file: Path) -> Iterator[Any]:
    from wandb.proto.wandb_internal_pb2 import Record

    data = run_file.read_bytes()
    assert data[:4] == b":W&B", f"{run_file} is not a W&B transaction log"
    pos, record = 7, b""  # after wandb's own header: ident, magic, version
    while pos + 7 <= len(data):
        if BLOCK - pos % BLOCK < 7:  # a block's tail too short for a header is padding
            pos += BLOCK - pos % BLOCK
            continue
        _crc, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        record = chunk if kind in (1, 2) else record + chunk  # FULL, FIRST; MIDDLE, LAST continue one
        if kind in (1, 4):
            yield Record.FromString(record)


def offline_run(root: Path) -> tuple[dict[int, dict[str, Any]], dict[str, Any], str]:
    """(history by step, config, run name) of the one offline run under ``root``."""
    files = list(root.glob("wandb/offline-run-*/run-*.wandb"))
    assert len(files) == 1, f"not one offline W&B run under {root}: {files}"
    history: dict[int, dict[str, Any]] = {}
    config: dict[str, Any] = {}
    name = ""
    for record in wandb_records(files[0]):
        kind = record.WhichOneof("record_type")
        if kind == "history":
            row = {item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in record.history.item}
            history[record.history.step.num] = row
        elif kind == "config":
            config.update({item.key: json.loads(item.value_json) for item in record.config.update})
        elif kind == "run":
            name = record.run.display_name  # rsl_rl's name first, then the one lapp gives it
    return history, config, name


def processes_with(marker: str) -> list[int]:
    """Ids of the processes whose environment holds ``marker`` (this test's folder)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                if marker.encode() in (entry / "environ").read_bytes():
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


@pytest.fixture
def wandb_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, str]]:
    """W&B offline with its folders in tmp_path and no key; afterwards no wandb process of this test lives."""
    pytest.importorskip("wandb")
    for name in [n for n in os.environ if n.startswith("WANDB_")]:
        monkeypatch.delenv(name)
    marker = str(tmp_path / "wandb-home")
    values = {"WANDB_MODE": "offline", "WANDB_CACHE_DIR": f"{marker}/cache", "WANDB_CONFIG_DIR": f"{marker}/config",
              "WANDB_DATA_DIR": f"{marker}/data", "WANDB_DISABLE_GIT": "true"}
    for name, value in values.items():
        monkeypatch.setenv(name, value)
    monkeypatch.chdir(tmp_path)  # where wandb would put its files if lapp did not choose
    yield values
    if "wandb" in sys.modules:
        sys.modules["wandb"].teardown()  # this process's wandb service, if a test started one
    deadline, left = time.monotonic() + 15, processes_with(marker)
    while left and time.monotonic() < deadline:
        time.sleep(0.2)
        left = processes_with(marker)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"wandb processes outlived the test: {left}"


@pytest.mark.e2e
def test_wandb_run_holds_ppo_losses_and_lapp_scalars(tmp_path: Path, wandb_env: dict[str, str]) -> None:
    sets = [*SMALL, "train.iterations=2", "train.save_interval=2", "preference.relabel_interval=1",
            "train.logger=wandb", "train.wandb_project=lapp-test"]
    args = [LAPP, "train", str(TASKS / "plane.toml"), "--run-dir", str(tmp_path / "runs")]
    for item in sets:
        args += ["--set", item]
    out = subprocess.run(args, cwd=tmp_path, env={**os.environ, **wandb_env}, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    (run,) = (tmp_path / "runs" / "plane").iterdir()
    assert not (tmp_path / "wandb").exists(), "W&B wrote into the working folder, not the run folder"

    history, config, name = offline_run(run)
    assert sorted(history) == [0, 1]
    for step, row in history.items():
        for loss in ("ppo/value", "ppo/surrogate", "ppo/entropy"):
            assert math.isfinite(row[loss]), (step, loss, row)
        assert row["predictor/val_accuracy"] >= 0.0 and row["labels/usable"] > 0, row
    assert history[1]["labels/dataset_size"] > history[0]["labels/dataset_size"]  # the round of iteration 1
    assert name == f"plane/{run.name}"
    assert config["env_cfg"]["task"]["name"] == "plane" and config["env_cfg"]["train"]["logger"] == "wandb"
    assert config["train_cfg"]["logger"] == {"class_name": "WandbLogWriter", "project_name": "lapp-test"}
    assert list((run / "events").glob("events.out.tfevents.*")), "rsl_rl's W&B writer keeps TensorBoard's files"


def _iteration(it: int) -> dict[str, Any]:
    return {"iteration": it, "preference": False, "env_reward": 0.5, "steps_per_s": 1.0, "collect_s": 1.0,
            "update_s": 1.0, "env_s": 1.0, "physics_s": 1.0, "pref_inference_s": 0.0,
            "losses": {"value": 0.1, "surrogate": -0.1}, "env_log": {}, "rounds": []}


def _round(it: int, accuracy: float) -> dict[str, Any]:
    counters = dict.fromkeys(("errors", "ties", "dropped", "request_errors", "failed_prompts", "failed_rounds",
                              "failed_in_a_row", "usable", "dataset_size", "prompt_tokens", "completion_tokens"), 1)
    return {"iteration": it, "labels": [1, 0, 0, 0], **counters, "cost": None, "agreement": None,
            "val_accuracy": accuracy, "train_loss": 0.5, "val_loss": 0.6, "fit_seconds": 0.1}


@pytest.mark.integration
def test_wandb_keeps_a_round_that_reaches_the_logger_after_later_iterations(
        tmp_path: Path, wandb_env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WANDB_DIR", str(tmp_path / "wandb-dir"))  # a folder the user chose is kept
    monkeypatch.setenv("WANDB_CONSOLE", "off")  # pytest holds this process's stdout
    (tmp_path / "wandb-dir").mkdir()
    spec = load_task(TASKS / "plane.toml", ["train.logger=wandb"])
    events = tmp_path / "runs" / "plane" / "r1" / "events"
    events.mkdir(parents=True)
    logger = RunLogger(events, spec)
    logger.open()
    try:
        logger.log({"rounds": [_round(-1, 0.6)]})  # the initial labels
        for it in range(3):
            info = _iteration(it)
            if it == 2:  # a background job launched at iteration 0, applied at iteration 2
                info["rounds"] = [_round(0, 0.8)]
            logger.log(info)
    finally:
        logger.close()
    assert not (events.parent / "wandb").exists()
    history, _config, _name = offline_run(tmp_path / "wandb-dir")
    assert sorted(history) == [0, 1, 2]
    assert history[0]["predictor/val_accuracy"] == pytest.approx(0.6)
    assert history[2]["predictor/val_accuracy"] == pytest.approx(0.8), "W&B dropped a round logged at an older step"
    assert history[2]["ppo/value"] == pytest.approx(0.1)


@pytest.mark.e2e
def test_wandb_logger_without_wandb_is_exit_2_before_a_run_folder(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "wandb", None)  # what an install without the extra finds
    code, _, err = lapp_in_process(monkeypatch, capsys, "train", str(TASKS / "plane.toml"), "--run-dir",
                            str(tmp_path / "runs"), "--set", "train.logger=wandb")
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert "train.logger" in err and "pip install 'lapp-cli[wandb]'" in err, err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("spec.toml"))


@pytest.mark.e2e
def test_unknown_logger_is_exit_2_naming_the_key_and_the_choices(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    assert load_task(TASKS / "plane.toml").train.logger == "tensorboard"
    code, _, err = lapp_in_process(monkeypatch, capsys, "train", str(TASKS / "plane.toml"), "--run-dir",
                            str(tmp_path / "runs"), "--set", "train.logger=neptune")
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert "train.logger" in err and "'tensorboard'" in err and "'wandb'" in err, err
    assert not (tmp_path / "runs").exists()


@pytest.mark.integration
def test_wandb_run_that_cannot_start_is_one_line_naming_train_logger(
        tmp_path: Path, wandb_env: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("WANDB_MODE")  # online, but with no key anywhere: wandb refuses before any request
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # no ~/.netrc
    # should a later wandb try the server anyway: a closed local port, and a bounded wait
    monkeypatch.setenv("WANDB_BASE_URL", "http://127.0.0.1:9")
    monkeypatch.setenv("WANDB_INIT_TIMEOUT", "20")
    monkeypatch.setenv("WANDB_CONSOLE", "off")
    spec = load_task(TASKS / "plane.toml", ["train.logger=wandb"])
    events = tmp_path / "runs" / "plane" / "r1" / "events"
    events.mkdir(parents=True)
    with pytest.raises(SpecError) as err:
        RunLogger(events, spec).open()
    assert err.value.key == "train.logger" and "\n" not in str(err.value)
    assert "W&B did not start a run" in str(err.value) and "WANDB_MODE=offline" in str(err.value)
