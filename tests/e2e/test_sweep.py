"""`lapp sweep`: real trials (MuJoCo, rsl_rl, `lapp eval`) in a process pool and on a Ray head on loopback,
resume of a killed sweep, more iterations and metrics for an evaluated one, bad sweeps one line each."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from lapp_cli.sweep.runner import checkpoint_points
from lapp_cli.sweep.trials import SweepDir
from lapp_cli.validate import load_task
from tests.conftest import LAPP, ROOT, sweep_file, tiny_sweep

pytestmark = pytest.mark.e2e


def lapp(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_a_bad_sweep_is_one_line_per_problem_before_any_trial_starts(tmp_path: Path) -> None:
    path = sweep_file(tmp_path, """
        [sweep]
        tasks = ["plane"]
        colour = "red"
        [settings]
        typo = ["preference.betta=2.0"]
        """)
    out = lapp("sweep", str(path), "--dir", str(tmp_path / "s"))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert f"{path}: sweep.colour: unknown key" in out.stderr
    path.write_text(path.read_text().replace('colour = "red"\n', ""))
    out = lapp("sweep", str(path), "--dir", str(tmp_path / "s"))
    assert out.returncode == 2 and "settings.typo (plane)" in out.stderr and "preference.betta" in out.stderr
    assert not (tmp_path / "s").exists()


def test_a_tiny_sweep_trains_evaluates_and_reports_with_the_thread_budget(tmp_path: Path) -> None:
    path = tiny_sweep(tmp_path, 'lapp = []\nppo = ["preference.enabled=false"]')
    folder = tmp_path / "sweep"
    out = lapp("sweep", str(path), "--dir", str(folder))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "2 evaluated, 0 failed" in out.stdout
    sweep = SweepDir(folder)
    for trial_id, preference in (("plane-lapp-s0", True), ("plane-ppo-s0", False)):
        trial = sweep.load(trial_id)
        assert trial.state == "evaluated" and len(trial.sessions) == 1 and len(trial.spec_digest or "") == 64
        run_spec = load_task(Path(trial.run) / "spec.toml", from_run=True)
        # the per-trial budget: one MuJoCo thread and one torch thread, whatever the task file says
        assert run_spec.sim.solver.nthread == 1 and run_spec.train.torch_threads == 1
        assert run_spec.preference.enabled is preference
        (row,) = sweep.load_eval(trial_id)
        assert row["iteration"] == 2 and row["env_steps"] > 0 and 0 < row["minutes"] < 10
        assert set(row["metrics"]) >= {"velocity_error", "forward_velocity", "fall_rate"}
    report = json.loads(lapp("report", str(folder), "--json").stdout)
    assert [(c["setting"], c["checkpoints"][0]["iteration"]) for c in report["cells"]] == [("lapp", 2), ("ppo", 2)]
    again = lapp("sweep", str(path), "--dir", str(folder))  # nothing left to do: nothing is run again
    assert again.returncode == 0 and "2 already evaluated" in again.stdout
    assert len(sweep.load("plane-lapp-s0").sessions) == 1


def test_a_killed_sweep_resumes_its_trials_from_their_checkpoints(tmp_path: Path) -> None:
    path = tiny_sweep(tmp_path, 'ppo = ["preference.enabled=false"]', seeds="[0, 1]", iterations=6, parallel=1)
    folder = tmp_path / "sweep"
    proc = subprocess.Popen([LAPP, "sweep", str(path), "--dir", str(folder)], cwd=ROOT, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = folder / "trials" / "plane-ppo-s0" / "runs"
    deadline = time.time() + 300
    while not list(first.glob("*/*/checkpoints/000002/meta.json")) and time.time() < deadline:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its trial, mid-run
    proc.wait()
    while _group_alive(proc.pid) and time.time() < deadline:  # the trial's own process dies a moment later
        time.sleep(0.1)
    sweep = SweepDir(folder)
    killed = sweep.load("plane-ppo-s0")
    assert killed.state == "training" and killed.sessions[-1][1] is None
    (run,) = first.glob("*/*/spec.toml")
    last_saved = checkpoint_points(run.parent)[-1].saved
    out = lapp("sweep", str(path), "--dir", str(folder))
    assert out.returncode == 0, out.stdout + out.stderr
    resumed = sweep.load("plane-ppo-s0")
    assert list(first.glob("*/*/spec.toml")) == [run]  # the same run, continued: no second run folder
    assert resumed.run == str(run.parent) and len(resumed.sessions) == 2
    # the killed session ends at its last checkpoint: the time between the sessions is not training time
    assert resumed.sessions[0][1] == last_saved <= resumed.sessions[1][0]
    assert [r["iteration"] for r in sweep.load_eval("plane-ppo-s0")] == [2, 4, 6]
    assert sweep.load("plane-ppo-s1").state == "evaluated"


def test_a_sweep_asked_for_more_iterations_trains_its_evaluated_trials_on(tmp_path: Path) -> None:
    path = tiny_sweep(tmp_path, 'ppo = ["preference.enabled=false"]', extra="iterations = 2")
    folder = tmp_path / "sweep"
    assert lapp("sweep", str(path), "--dir", str(folder)).returncode == 0
    sweep = SweepDir(folder)
    run = sweep.load("plane-ppo-s0").run
    longer = lapp("sweep", str(path), "--dir", str(folder), "--set", "sweep.iterations=4")
    assert longer.returncode == 0, longer.stdout + longer.stderr
    assert "1 trained to fewer than 4 iterations" in longer.stdout and "1 evaluated" in longer.stdout
    trial = sweep.load("plane-ppo-s0")
    assert trial.run == run and trial.state == "evaluated" and len(trial.sessions) == 2  # the same run, on
    assert [r["iteration"] for r in sweep.load_eval("plane-ppo-s0")] == [2, 4]  # only the new one evaluated
    again = lapp("sweep", str(path), "--dir", str(folder), "--set", "sweep.iterations=4")
    assert "1 already evaluated" in again.stdout and "fewer than" not in again.stdout


def test_a_metric_added_to_an_evaluated_sweep_is_evaluated_alone_without_training(tmp_path: Path) -> None:
    path = tiny_sweep(tmp_path, 'ppo = ["preference.enabled=false"]')
    folder = tmp_path / "sweep"
    first = lapp("sweep", str(path), "--dir", str(folder), "--set", 'eval.metrics=["fall_rate"]')
    assert first.returncode == 0, first.stdout + first.stderr
    sweep = SweepDir(folder)
    (row,) = sweep.load_eval("plane-ppo-s0")
    assert "fall_rate" in row["metrics"] and "velocity_error" not in row["metrics"]
    # a value no evaluation gives: it survives only if fall_rate is not evaluated again
    row["metrics"]["fall_rate"] = {"mean": 0.123, "std": 0.0}
    sweep.save_eval("plane-ppo-s0", [row])
    more = lapp("sweep", str(path), "--dir", str(folder))  # the file's own metrics: velocity_tracking too
    assert more.returncode == 0, more.stdout + more.stderr
    assert "1 evaluated without every metric of eval.metrics" in more.stdout and "1 evaluated" in more.stdout
    (row,) = sweep.load_eval("plane-ppo-s0")
    assert row["metrics"]["fall_rate"] == {"mean": 0.123, "std": 0.0}
    assert {"velocity_error", "forward_velocity"} <= set(row["metrics"])
    assert len(sweep.load("plane-ppo-s0").sessions) == 1  # no training
    again = lapp("sweep", str(path), "--dir", str(folder))
    assert "1 already evaluated" in again.stdout and "without every metric" not in again.stdout


def test_kill_of_a_sweep_stops_its_trials_at_a_checkpoint_and_a_rerun_finishes_them(tmp_path: Path) -> None:
    path = tiny_sweep(tmp_path, 'ppo = ["preference.enabled=false"]', seeds="[0, 1]", iterations=40, parallel=1)
    folder = tmp_path / "sweep"
    # started in the background of a script: SIGINT is ignored there, `kill PID` (SIGTERM) is the way to stop
    proc = subprocess.Popen([LAPP, "sweep", str(path), "--dir", str(folder)], cwd=ROOT, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    first = folder / "trials" / "plane-ppo-s0" / "runs"
    deadline = time.time() + 300
    while not list(first.glob("*/*/checkpoints/000002/meta.json")) and time.time() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)  # the sweep only, not its process group
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 130, out
    assert not _group_alive(proc.pid)  # its trial stopped with it: nothing is left writing the run
    sweep = SweepDir(folder)
    stopped = sweep.load("plane-ppo-s0")
    assert stopped.state == "stopped" and sweep.load("plane-ppo-s1").state == "pending"
    (run,) = first.glob("*/*/spec.toml")
    saved = sorted(p.name for p in (run.parent / "checkpoints").iterdir())
    assert saved[-1] != "000040"  # stopped mid-run, at a checkpoint of its own
    rerun = lapp("sweep", str(path), "--dir", str(folder), "--set", "eval.checkpoints=\"latest\"")
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    assert sweep.load("plane-ppo-s0").state == "evaluated" and len(sweep.load("plane-ppo-s0").sessions) == 2
    assert sweep.load("plane-ppo-s1").state == "evaluated"


def _group_alive(pgid: int) -> bool:
    """Whether a process of group ``pgid`` still runs (zombies, dead but not reaped, do not count)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except OSError:
            continue
        if len(fields) > 2 and fields[2] == str(pgid) and fields[0] != "Z":
            return True
    return False


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# Ray's head binds these besides --port; each gets a free port, so two heads on one machine do not collide
RAY_PORTS = ("--node-manager-port", "--object-manager-port", "--ray-client-server-port", "--metrics-export-port",
             "--dashboard-agent-listen-port", "--dashboard-agent-grpc-port", "--runtime-env-agent-port")


def _processes_with(marker: str) -> list[int]:
    """Ids of the processes whose environment holds ``marker`` (the Ray head of one test and its workers)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit() and int(entry.name) != os.getpid():
            try:
                if f"{marker}\0".encode() in (entry / "environ").read_bytes():  # the whole variable
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


def _stop_ray_head(marker: str) -> None:
    """This test's Ray processes only (`ray stop` would stop every Ray cluster on the machine)."""
    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        for pid in _processes_with(marker):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.monotonic() + wait
        while _processes_with(marker) and time.monotonic() < deadline:
            time.sleep(0.2)


def test_the_same_trials_run_on_a_ray_head_on_loopback(tmp_path: Path) -> None:
    ray_cli = Path(sys.executable).parent / "ray"
    assert ray_cli.is_file(), "Ray is a test dependency (pip install -e '.[dev]')"
    port = _free_port()
    token = tmp_path / "ray_token"  # the head and the sweep's driver share a cluster token (Ray's token auth)
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    marker = f"LAPP_TEST_RAY_HEAD={tmp_path}"  # in the environment of every process of this test's head
    temp = Path(tempfile.mkdtemp(prefix="lapp-ray-"))  # its sessions and sockets, apart from other heads' /tmp/ray
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_TOKEN_PATH": str(token),
           "LAPP_TEST_RAY_HEAD": str(tmp_path)}
    ports = [arg for flag in RAY_PORTS for arg in (flag, str(_free_port()))]
    start = subprocess.run([str(ray_cli), "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
                            "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
                            f"--temp-dir={temp}", *ports],
                           capture_output=True, text=True, timeout=180, env=env)
    assert start.returncode == 0, start.stderr
    try:
        path = tiny_sweep(tmp_path, 'ppo = ["preference.enabled=false"]', seeds="[0, 1]")
        folder = tmp_path / "sweep"
        out = subprocess.run([LAPP, "sweep", str(path), "--dir", str(folder), "--ray", f"127.0.0.1:{port}"],
                             cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
        assert out.returncode == 0, out.stdout + out.stderr
        sweep = SweepDir(folder)
        for trial_id in ("plane-ppo-s0", "plane-ppo-s1"):
            trial = sweep.load(trial_id)
            assert trial.state == "evaluated" and [r["iteration"] for r in sweep.load_eval(trial_id)] == [2]
            assert load_task(Path(trial.run) / "spec.toml", from_run=True).sim.solver.nthread == 1
    finally:
        _stop_ray_head(marker)
        shutil.rmtree(temp, ignore_errors=True)


def test_set_overrides_sweep_keys_and_a_warm_start_sweep_refuses_to_run_without_its_source() -> None:
    out = lapp("sweep", str(ROOT / "experiments" / "plane.toml"), "--dry-run", "--set", "sweep.iterations=7",
               "--set", "sweep.seeds=[4]")
    assert out.returncode == 0, out.stderr
    commands = [line for line in out.stdout.splitlines() if ": train plane" in line]
    assert len(commands) == 2 and all("--seed 4 " in c and "--iterations 7 " in c for c in commands)
    refused = lapp("sweep", str(ROOT / "experiments" / "transfer.toml"), "--dry-run")
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert "sweep.init_from" in refused.stderr and "--set" in refused.stderr
    bad = lapp("sweep", str(ROOT / "experiments" / "plane.toml"), "--dry-run", "--set", "sweep.iterationz=7")
    assert bad.returncode == 2 and "sweep.iterationz" in bad.stderr and "unknown key" in bad.stderr


def test_only_runs_the_named_settings_and_seeds_and_refuses_a_name_the_sweep_lacks() -> None:
    labels = str(ROOT / "experiments" / "labels.toml")
    out = lapp("sweep", labels, "--dry-run", "--only", "third_uniform_noisy,third_disagreement_noisy")
    assert out.returncode == 0, out.stderr
    ids = [line.split(":")[0].strip() for line in out.stdout.splitlines() if ": train plane" in line]
    assert ids == [f"plane-{s}-s{seed}" for s in ("third_uniform_noisy", "third_disagreement_noisy")
                   for seed in (0, 1, 2)]
    out = lapp("sweep", labels, "--dry-run", "--only", "every_pair,s1")
    assert [line.split(":")[0].strip() for line in out.stdout.splitlines() if ": train plane" in line] == [
        "plane-every_pair-s1"]
    out = lapp("sweep", labels, "--dry-run", "--only", "plane-every_pair-s0,plane-third_uniform-s2")
    assert [line.split(":")[0].strip() for line in out.stdout.splitlines() if ": train plane" in line] == [
        "plane-every_pair-s0", "plane-third_uniform-s2"]
    bad = lapp("sweep", labels, "--dry-run", "--only", "third_unifrom")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert "--only" in bad.stderr and "'third_unifrom'" in bad.stderr and "third_uniform" in bad.stderr
    for nothing in (",", "every_pair,s7"):
        assert lapp("sweep", labels, "--dry-run", "--only", nothing).returncode == 2
