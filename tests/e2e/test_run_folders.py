"""Run folders are shared, damaged and raced over: nothing of a run is lost, nothing in one runs code, every
bad file is one line (exit 2).

One real tiny run (made through the CLI, in a folder whose name holds rich markup) is copied per case."""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from rich.console import Console

from lapp_cli.evaluation.commands import run_eval, run_export, run_play, run_plot
from lapp_cli.spec import SpecError
from lapp_cli.training.loop import Trainer
from lapp_cli.training.run import run_training
from lapp_cli.training.rundir import RunDir
from lapp_cli.validate import load_task
from tests.conftest import LAPP, ROOT, SMALL, TASKS

pytestmark = [pytest.mark.e2e, pytest.mark.xdist_group("made_run")]


# Two iterations, one checkpoint (000002); relabel_interval 3 > 2 leaves pairs pending in it.
TINY = [*SMALL, "train.iterations=2", "train.save_interval=2", "preference.relabel_interval=3",
        "sim.episode_length_s=1.0"]


def sets(items: list[str]) -> list[str]:
    return [arg for item in items for arg in ("--set", item)]


def lapp(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)


def one_line_error(out: subprocess.CompletedProcess[str]) -> str:
    """The CLI failed as bad input: exit 2 and one plain line on stderr."""
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == 2, out.stderr + out.stdout
    assert "Traceback" not in out.stderr and len(lines) == 1, out.stderr
    return lines[0]


def quiet() -> Console:
    return Console(file=io.StringIO(), width=200)


def digest(run: RunDir) -> dict[str, str]:
    return {str(p.relative_to(run.path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(run.checkpoints.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory) -> RunDir:
    root = tmp_path_factory.mktemp("made") / "x[red]" / "runs[" / "b]"  # the path holds "[red]" and "[/b]"
    out = lapp("train", str(TASKS / "plane.toml"), "--run-dir", str(root), *sets(TINY))
    assert out.returncode == 0, out.stderr + out.stdout
    (path,) = root.glob("plane/*")
    assert f"run directory: {path}" in out.stdout  # printed as text, not eaten or crashed on as markup
    return RunDir(path)


@pytest.fixture
def run(made: RunDir, tmp_path: Path) -> RunDir:
    shutil.copytree(made.path, tmp_path / "run")
    return RunDir(tmp_path / "run")


def refused_resume(run: RunDir, *overrides: str) -> SpecError:
    with pytest.raises(SpecError) as info:
        run_training(None, list(overrides), str(run.path), quiet())
    assert len(info.value.lines()) == 1 and "\n" not in str(info.value)
    return info.value


# --- 1. resume never loses a run ----------------------------------------------------------------


def test_resume_uses_the_newest_complete_checkpoint_and_says_why(run: RunDir) -> None:
    newer = run.checkpoints / "000004"
    shutil.copytree(run.checkpoints / "000002", newer)
    meta = json.loads((newer / "meta.json").read_text())
    (newer / "meta.json").write_text(json.dumps({**meta, "iteration": 4}))
    (newer / "trainer.pt").unlink()  # the newest checkpoint is incomplete
    (run.path / "latest").write_bytes(b"\xff\x00garbage")
    killed_save = run.checkpoints / ".tmp-000003-999"
    killed_save.mkdir()
    (killed_save / "policy.pt").write_bytes(b"half")
    kept = {k: v for k, v in digest(run).items() if "000002" in k}

    chosen, note = run.resume_point()
    assert chosen == run.checkpoints / "000002" and run.latest_checkpoint() == chosen
    assert "'latest' names" in note and "000004 (trainer.pt is missing or empty)" in note

    out = lapp("train", "--resume", str(run.path), "--iterations", "3")
    assert out.returncode == 0, out.stderr + out.stdout
    assert "using checkpoint 000002, the newest complete one" in out.stdout
    assert "removed .tmp-000003-999" in out.stdout and not killed_save.exists()
    assert "continuing at iteration 3" in out.stdout
    assert {k: v for k, v in digest(run).items() if "000002" in k} == kept
    chosen, note = run.resume_point()
    assert chosen.name == "000003" and note.endswith("skipped 000004 (trainer.pt is missing or empty)")
    assert (run.path / "latest").read_text() == "000003" and not (run.path / "lock").exists()


def test_resume_refuses_when_no_checkpoint_is_complete(run: RunDir) -> None:
    (run.path / "latest").unlink()
    (run.checkpoints / "000002" / "policy.pt").write_bytes(b"")
    before = digest(run)
    error = refused_resume(run)
    assert "no complete checkpoint" in str(error) and "policy.pt is missing or empty" in str(error)
    assert digest(run) == before and not list(run.checkpoints.glob(".tmp-*"))
    empty = RunDir(run.path.parent / "empty")
    (empty.checkpoints).mkdir(parents=True)
    (empty.path / "spec.toml").write_text((run.path / "spec.toml").read_text())
    assert empty.resume_point() == (None, "the run has no checkpoint yet: starting at iteration 0")


def test_a_new_run_never_goes_into_an_existing_run(run: RunDir) -> None:
    before = sorted(p.name for p in run.path.iterdir())
    for root in (run.path, run.checkpoints / "000002"):
        with pytest.raises(SpecError, match="inside the existing run"):
            run_training(str(TASKS / "plane.toml"), [*TINY, f"train.run_dir={str(root)!r}"], None, quiet())
    assert sorted(p.name for p in run.path.iterdir()) == before
    twins = [RunDir.create(run.path.parent / "fresh", "plane", 0, "x") for _ in range(3)]
    assert len({t.path for t in twins}) == 3  # same second, same seed: three folders, none reused


def test_checkpoints_written_before_these_fields_still_load(run: RunDir) -> None:
    ckpt = run.checkpoints / "000002"
    meta = json.loads((ckpt / "meta.json").read_text())
    del meta["files"]  # older checkpoints list no files: policy.pt and trainer.pt are required
    (ckpt / "meta.json").write_text(json.dumps(meta))
    state = torch.load(ckpt / "trainer.pt", weights_only=True)
    old = ("request_errors", "failed_prompts", "failed_rounds", "failed_in_a_row")
    state["totals"] = {k: v for k, v in state["totals"].items() if k not in old}
    torch.save(state, ckpt / "trainer.pt")
    assert run.resume_point() == (ckpt, None)
    trainer = Trainer(load_task(run.spec_file), run, log=lambda _msg: None)
    try:
        trainer.restore(ckpt)
    finally:
        trainer.env.close()
    assert trainer.iteration == 1 and trainer.totals.pairs_labelled == 24 and trainer.totals.request_errors == 0
    (ckpt / "trainer.pt").unlink()
    assert run.latest_checkpoint() is None


# --- 2. nothing in a run folder executes code -----------------------------------------------------


class Exploit:
    """What a crafted checkpoint holds: unpickling it calls os.mkdir(marker)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return (os.mkdir, (str(self.marker),))


def test_a_crafted_policy_or_trainer_file_runs_nothing(run: RunDir, tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    ckpt = run.checkpoints / "000002"
    good_policy = (ckpt / "policy.pt").read_bytes()
    torch.save({"actor_state_dict": Exploit(marker), "iter": 2}, ckpt / "policy.pt")
    before = digest(run)
    line = one_line_error(lapp("eval", str(run.path), "--episodes", "1", "--metric", "fall_rate"))
    assert "policy.pt" in line and "refusing to load" in line
    assert "refusing to load" in str(refused_resume(run))
    with pytest.raises(SpecError, match="refusing to load"):
        run_export(run.path, "onnx", quiet(), out=tmp_path / "p.onnx")
    assert digest(run) == before
    (ckpt / "policy.pt").write_bytes(good_policy)
    torch.save({"torch_rng": Exploit(marker), "totals": {}}, ckpt / "trainer.pt")
    before = digest(run)
    line = one_line_error(lapp("train", "--resume", str(run.path)))
    assert "trainer.pt" in line and "refusing to load" in line
    assert not marker.exists(), "a file in the run folder ran code"
    assert digest(run) == before


# --- 3. one writer per run -------------------------------------------------------------------------


def test_a_second_writer_is_refused_and_a_dead_ones_lock_taken_over(run: RunDir) -> None:
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom lapp_cli.training.rundir import RunDir\n"
                               "lock = RunDir(sys.argv[1]).lock().acquire()\nprint('held', flush=True)\n"
                               "time.sleep(300)", str(run.path)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = digest(run)
        line = one_line_error(lapp("train", "--resume", str(run.path)))
        assert f"being written by PID {holder.pid} on host" in line
        assert digest(run) == before
    finally:
        holder.kill()
        holder.wait()
    assert json.loads((run.path / "lock").read_text())["pid"] == holder.pid  # SIGKILL left it behind
    out = lapp("train", "--resume", str(run.path), "--iterations", "2")
    assert out.returncode == 0, out.stderr + out.stdout
    assert f"taking over the stale lock of PID {holder.pid}" in out.stdout
    assert not (run.path / "lock").exists()  # released on exit


def test_lock_file_rules_in_one_process(run: RunDir) -> None:
    logged: list[str] = []
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        (run.path / "lock").write_text(json.dumps({"pid": sleeper.pid, "host": socket.gethostname()}))
        with pytest.raises(SpecError, match=f"PID {sleeper.pid}"):  # alive here: respected even without flock
            run.lock(logged.append).acquire()
    finally:
        sleeper.kill()
        sleeper.wait()
    with run.lock(logged.append):  # the PID is dead now: taken over
        assert json.loads((run.path / "lock").read_text())["pid"] == os.getpid()
        with pytest.raises(SpecError, match=f"PID {os.getpid()}"):
            run.lock(logged.append).acquire()
    assert logged == [f"taking over the stale lock of PID {sleeper.pid} on host {socket.gethostname()}: "
                      "that process is no longer running"]
    with pytest.raises(KeyboardInterrupt), run.lock():
        raise KeyboardInterrupt  # Ctrl-C
    assert not (run.path / "lock").exists()


# --- 4. every damaged file is one line, and changes nothing -----------------------------------------


FILES = ["policy.pt", "trainer.pt", "meta.json", "predictor/weights.pt", "dataset.npz", "pending.npz"]
DAMAGE = {"half": lambda b: b[: len(b) // 2], "garbage": lambda b: bytes(range(256)) * 4, "empty": lambda b: b""}


@pytest.mark.parametrize("damage", list(DAMAGE))
@pytest.mark.parametrize("name", FILES)
def test_a_damaged_checkpoint_file_is_one_line_on_resume(run: RunDir, name: str, damage: str) -> None:
    path = run.checkpoints / "000002" / name
    path.write_bytes(DAMAGE[damage](path.read_bytes()))
    before = digest(run)
    error = refused_resume(run)
    assert Path(name).name in str(error)
    assert digest(run) == before


@pytest.mark.parametrize("damage", list(DAMAGE))
@pytest.mark.parametrize("name", ["policy.pt", "meta.json"])
def test_a_damaged_checkpoint_file_is_one_line_on_eval(run: RunDir, name: str, damage: str) -> None:
    path = run.checkpoints / "000002" / name
    path.write_bytes(DAMAGE[damage](path.read_bytes()))
    before = digest(run)
    for checkpoint in ("latest", "2"):
        with pytest.raises(SpecError) as info:
            run_eval(run.path, "fall_rate", quiet(), checkpoint=checkpoint, episodes=1)
        assert len(info.value.lines()) == 1 and name in str(info.value)
    assert digest(run) == before


def _damaged_newest(run: RunDir) -> Path:
    """A complete checkpoint 000004 (a copy of 000002) named by ``latest``, then its meta.json damaged."""
    newer = run.checkpoints / "000004"
    shutil.copytree(run.checkpoints / "000002", newer)
    meta = json.loads((newer / "meta.json").read_text())
    (newer / "meta.json").write_text(json.dumps({**meta, "iteration": 4}))
    (run.path / "latest").write_text("000004")
    assert run.latest_checkpoint() == newer
    (newer / "meta.json").write_bytes(b"{\"iteration\": 4, \"fi")  # cut off mid-write
    return newer / "meta.json"


def test_eval_falls_back_to_the_newest_complete_checkpoint_and_says_so(run: RunDir) -> None:
    damaged = _damaged_newest(run)
    before = digest(run)
    out = lapp("eval", str(run.path), "--episodes", "1", "--metric", "fall_rate", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["checkpoint"] == 2  # stdout stays the one JSON object
    notes = [line for line in out.stderr.splitlines() if line.strip()]
    assert notes == [f"note: {run.path}: using checkpoint 000002, the newest complete one: skipped 000004 "
                     "(meta.json is damaged)"], out.stderr
    line = one_line_error(lapp("eval", str(run.path), "--episodes", "1", "--metric", "fall_rate",
                               "--checkpoint", "4"))
    assert line.startswith(f"error: {damaged}: checkpoint 4 is incomplete: meta.json is damaged"), line
    assert "the newest complete one is 2" in line
    assert digest(run) == before


def test_export_plot_and_play_fall_back_as_eval_does(run: RunDir, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    damaged = _damaged_newest(run)
    note = f"note: {run.path}: using checkpoint 000002, the newest complete one: skipped 000004 (meta.json is damaged)"
    calls = {
        "export": lambda checkpoint: run_export(run.path, "onnx", quiet(), checkpoint=checkpoint),
        "plot": lambda checkpoint: run_plot(run.path, quiet(), out=tmp_path / "plots", checkpoint=checkpoint),
    }
    for name, call in calls.items():
        capsys.readouterr()
        assert call("latest") == 0, name
        assert capsys.readouterr().err.split("\n")[0] == note, name
        with pytest.raises(SpecError) as info:
            call("4")
        assert info.value.file == str(damaged) and "meta.json is damaged" in str(info.value), name
    assert (run.path / "export" / "policy_000002.onnx").is_file()  # named by the checkpoint it holds
    assert (tmp_path / "plots" / "gait.png").is_file()
    # play renders in a process of its own (the OpenGL platform is chosen before MuJoCo is imported)
    play = ["play", str(run.path), "--frames", str(tmp_path / "frames"), "--seconds", "0.1", "--width", "64",
            "--height", "48"]
    out = lapp(*play)
    assert out.returncode == 0 and out.stderr.splitlines()[0] == note, out.stderr
    assert list((tmp_path / "frames").glob("frame_*.png"))
    assert str(damaged) in one_line_error(lapp(*play, "--checkpoint", "4"))


def test_damaged_files_and_bad_arguments_through_the_cli(run: RunDir) -> None:
    (run.checkpoints / "000002" / "dataset.npz").write_bytes(b"PK\x03\x04 not a zip")
    before = digest(run)
    assert "dataset.npz" in one_line_error(lapp("train", "--resume", str(run.path)))
    assert "'latest', not 'abc'" in one_line_error(lapp("eval", str(run.path), "--checkpoint", "abc"))
    assert digest(run) == before


def test_a_changed_network_shape_is_one_line(run: RunDir) -> None:
    before = digest(run)
    error = refused_resume(run, "ppo.actor_hidden=[64]")
    assert "policy.pt" in str(error) and "size mismatch" in str(error)
    with pytest.raises(SpecError, match="does not fit the networks"):
        run_eval(run.path, "fall_rate", quiet(), episodes=1, overrides=["ppo.actor_hidden=[64]"])
    assert digest(run) == before


# --- 5. output paths are checked before anything is loaded or rendered ---------------------------


def test_unwritable_outputs_fail_before_any_work(run: RunDir, tmp_path: Path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("a regular file")
    # the policy is damaged too: an output check that came after loading would report policy.pt instead
    (run.checkpoints / "000002" / "policy.pt").write_bytes(b"garbage")
    calls = {
        "--video": lambda: run_play(run.path, quiet(), video=afile / "x.mp4"),
        "--frames": lambda: run_play(run.path, quiet(), frames=afile / "frames"),
        "--out": lambda: run_export(run.path, "onnx", quiet(), out=afile / "p.onnx"),
        "--out ": lambda: run_plot(run.path, quiet(), out=afile / "plots"),
        "train.run_dir": lambda: run_training(str(TASKS / "plane.toml"),
                                              [*TINY, f"train.run_dir={str(afile / 'runs')!r}"], None, quiet()),
    }
    for key, call in calls.items():
        with pytest.raises(SpecError) as info:
            call()
        assert info.value.key.startswith(key.strip()) and "is a file" in str(info.value), str(info.value)
    assert afile.read_text() == "a regular file"
