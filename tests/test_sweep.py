"""`lapp sweep` and `lapp report`: real trials (MuJoCo, rsl_rl, `lapp eval`) in a process pool and on a Ray
head on loopback, resume of a killed sweep, aggregation over seeds with known values, the shared cache."""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from lapp_cli.spec.errors import SpecError
from lapp_cli.sweep.commands import check_trials
from lapp_cli.sweep.report import load_summary, markdown, metric_curve, reward_curve
from lapp_cli.sweep.runner import checkpoint_points, cost_share, schedule
from lapp_cli.sweep.spec import load_sweep
from lapp_cli.sweep.trials import SweepDir, Trial, expand
from lapp_cli.validate import load_task

from .conftest import LAPP, ROOT, SMALL

TINY = [*SMALL, "train.iterations=2", "preference.initial_pairs=8", "preference.dataset_size=12"]


def sweep_file(tmp_path: Path, body: str, name: str = "tiny") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(textwrap.dedent(body), encoding="utf-8")
    return path


def tiny_sweep(tmp_path: Path, settings: str, seeds: str = "[0]", iterations: int = 2, extra: str = "",
               parallel: int = 2) -> Path:
    sets = ", ".join(json.dumps(s) for s in [*TINY, f"train.iterations={iterations}"])
    return sweep_file(tmp_path, f"""
        [sweep]
        tasks = ["plane"]
        seeds = {seeds}
        set = [{sets}]
        threads = 1
        parallel = {parallel}
        {extra}

        [settings]
        {settings}

        [eval]
        metrics = ["velocity_tracking", "fall_rate"]
        command = 1.0
        episodes = 2
        """)


def lapp(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_a_sweep_expands_tasks_by_settings_by_seeds_with_the_sweep_overrides_first(tmp_path: Path) -> None:
    path = sweep_file(tmp_path, """
        [sweep]
        tasks = ["plane", "bounding"]
        seeds = [0, 1]
        set = ["train.save_interval=25"]
        [settings]
        lapp = []
        ppo = ["preference.enabled=false"]
        """)
    spec = load_sweep(path)
    trials = expand(spec)
    assert spec.sweep.name == "tiny"
    assert [t.id for t in trials] == ["plane-lapp-s0", "plane-lapp-s1", "plane-ppo-s0", "plane-ppo-s1",
                                      "bounding-lapp-s0", "bounding-lapp-s1", "bounding-ppo-s0", "bounding-ppo-s1"]
    assert trials[2].overrides == ["train.save_interval=25", "preference.enabled=false"]


def test_a_setting_that_names_its_tasks_runs_on_those_only_and_an_unknown_one_is_refused(tmp_path: Path) -> None:
    body = """
        [sweep]
        tasks = ["cadence_high", "cadence_low"]
        seeds = [0]
        [settings]
        lapp = []
        ppo = { set = ["preference.enabled=false"], tasks = ["cadence_high"] }
        """
    trials = expand(load_sweep(sweep_file(tmp_path, body)))
    assert [t.id for t in trials] == ["cadence_high-lapp-s0", "cadence_high-ppo-s0", "cadence_low-lapp-s0"]
    assert trials[1].overrides == ["preference.enabled=false"]
    out = lapp("sweep", str(sweep_file(tmp_path, body.replace('tasks = ["cadence_high"]', 'tasks = ["plane"]'))),
               "--dry-run")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "settings.ppo.tasks: 'plane' is not one of sweep.tasks" in out.stderr


def test_a_trial_trained_before_its_task_file_changed_is_refused_not_mixed_in(tmp_path: Path) -> None:
    path = sweep_file(tmp_path, """
        [sweep]
        tasks = ["bounding"]
        seeds = [0]
        [settings]
        lapp = []
        """)
    spec = load_sweep(path)
    trials = expand(spec)
    check_trials(spec, trials, path)
    before = trials[0].spec_digest
    assert before is not None and len(before) == 64
    longer = load_sweep(path, ["sweep.iterations=1500"])  # a longer sweep trains the same trials on
    again = expand(longer)
    check_trials(longer, again, path)
    assert again[0].spec_digest == before
    sweep = SweepDir(tmp_path / "s")
    sweep.create("", trials)
    changed = expand(spec)
    changed[0].spec_digest = "0" * 64  # what the trial would train after an edit of tasks/bounding.toml
    assert sweep.create("", changed)[0].spec_digest == "0" * 64  # it had not started: it trains the new spec
    sweep.save(Trial(**{**vars(trials[0]), "state": "stopped", "run": str(tmp_path / "run")}))  # now it has
    with pytest.raises(SpecError, match="trained on another version of task 'bounding'"):
        sweep.create("", changed)
    sweep.save(Trial(**{**vars(trials[0]), "state": "stopped", "run": str(tmp_path / "run"), "spec_digest": None}))
    kept = sweep.create("", changed)[0]  # a trial of a folder from before digests is taken as it is
    assert kept.spec_digest is None and kept.state == "stopped"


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


def _synthetic_sweep(tmp_path: Path, name: str = "synthetic", criterion: bool = True) -> SweepDir:
    """Three seeds of two settings with known metric values at iterations 10, 20, 30."""
    folder = tmp_path / name
    spec_text = textwrap.dedent("""
        [sweep]
        tasks = ["plane"]
        seeds = [0, 1, 2]
        [settings]
        fast = []
        slow = []
        [eval]
        metrics = ["velocity_tracking"]
        """) + ("[eval.criterion]\nvelocity_error = { max = 0.1 }\n" if criterion else "")
    path = tmp_path / f"{name}.toml"
    path.write_text(spec_text)
    sweep = SweepDir(folder)
    trials = sweep.create(spec_text, expand(load_sweep(path)))
    errors = {"fast": [[0.5, 0.08, 0.05], [0.5, 0.2, 0.09], [0.5, 0.3, 0.2]],
              "slow": [[0.6, 0.5, 0.4], [0.6, 0.5, 0.09], [0.6, 0.5, 0.3]]}
    for trial in trials:
        rows = [{"iteration": 10 * (k + 1), "env_steps": 1000 * (k + 1), "minutes": 2.0 * (k + 1),
                 "labels": 100 * (k + 1),
                 "metrics": {"velocity_error": {"mean": e, "std": 0.0}}}
                for k, e in enumerate(errors[trial.setting][trial.seed])]
        trial.state = "evaluated"
        sweep.save(trial)
        sweep.save_eval(trial.id, rows)
    return sweep


def test_the_report_aggregates_seeds_and_the_time_to_criterion_exactly(tmp_path: Path) -> None:
    sweep = _synthetic_sweep(tmp_path)
    summary = load_summary([sweep.path])
    fast, slow = summary["cells"]
    last = fast["checkpoints"][-1]["metrics"]["velocity_error"]
    assert last["n"] == 3 and last["mean"] == pytest.approx((0.05 + 0.09 + 0.2) / 3)
    assert last["std"] == pytest.approx(0.0776, abs=1e-4)
    assert [s["reached"] and s["reached"]["iteration"] for s in fast["seeds"]] == [20, 30, None]
    assert fast["to_criterion"] == {"reached": 2, "of": 3, "minutes_median": 6.0, "env_steps_median": 3000,
                                    "labels_median": 300}
    # one seed of three reached: the median seed did not
    assert slow["to_criterion"] == {"reached": 1, "of": 3, "minutes_median": None, "env_steps_median": None,
                                    "labels_median": None}
    table = markdown(summary)
    assert "| plane | fast | 3 | 30 | 0.113 ± 0.078 | 2/3 | 6.0 | 3,000 | 300 |" in table
    assert "| plane | slow | 3 | 30 | 0.263 ± 0.16 | 1/3 | not reached | not reached | not reached |" in table
    out = lapp("report", str(sweep.path), "--out", str(tmp_path / "report"))
    assert out.returncode == 0, out.stderr
    # --metric takes the eval's group names as the sweep file's [eval] does: velocity_tracking is its two rows
    grouped = lapp("report", str(sweep.path), "--metric", "velocity_tracking", "--json")
    assert grouped.returncode == 0, grouped.stderr
    assert "velocity_error" in json.loads(grouped.stdout)["cells"][0]["checkpoints"][-1]["metrics"]
    assert (tmp_path / "report" / "curves.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "report" / "report.json").read_text())["cells"][0]["to_criterion"]["reached"] == 2


def test_a_cell_two_folders_share_gets_one_row_per_folder_named_by_its_folder(tmp_path: Path) -> None:
    before = _synthetic_sweep(tmp_path, "before", criterion=False)
    after = _synthetic_sweep(tmp_path, "after")
    summary = load_summary([before.path, after.path])
    assert [c["setting"] for c in summary["cells"]] == [f"fast ({before.path})", f"slow ({before.path})",
                                                        f"fast ({after.path})", f"slow ({after.path})"]
    table = markdown(summary)
    # the folder without a criterion has no time to it; the one with it keeps its own
    assert f"| plane | fast ({before.path}) | 3 | 30 | 0.113 ± 0.078 | – | – | – | – |" in table
    assert f"| plane | fast ({after.path}) | 3 | 30 | 0.113 ± 0.078 | 2/3 | 6.0 | 3,000 | 300 |" in table
    assert "Criterion: velocity_error ≤ 0.1" in table
    # cells only one folder has keep their plain setting name
    assert [c["setting"] for c in load_summary([after.path])["cells"]] == ["fast", "slow"]


def test_a_metric_curve_bands_the_seed_range_never_past_what_a_seed_measured(tmp_path: Path) -> None:
    fast = load_summary([_synthetic_sweep(tmp_path).path])["cells"][0]
    steps, mean, band = metric_curve(fast, "velocity_error")
    assert steps == [10, 20, 30]
    assert band.tolist() == [[0.5, 0.08, 0.05], [0.5, 0.3, 0.2]]  # mean - std at 30 would be 0.035
    assert mean[0] == pytest.approx(0.5)


def test_a_curve_leaves_out_a_checkpoint_only_some_seeds_were_evaluated_at(tmp_path: Path) -> None:
    sweep = _synthetic_sweep(tmp_path)
    stopped = sweep.load_eval("plane-fast-s0")  # seed 0 was stopped at 13 and that checkpoint evaluated
    stopped.insert(1, {**stopped[0], "iteration": 13, "metrics": {"velocity_error": {"mean": 9.0, "std": 0.0}}})
    sweep.save_eval("plane-fast-s0", stopped)
    fast = load_summary([sweep.path])["cells"][0]
    assert [p["iteration"] for p in fast["checkpoints"]] == [10, 13, 20, 30]  # the table keeps it, with 1 seed
    steps, mean, _ = metric_curve(fast, "velocity_error")
    assert steps == [10, 20, 30] and mean[-1] == pytest.approx((0.05 + 0.09 + 0.2) / 3)


def test_a_damaged_sweep_folder_is_one_clear_error(tmp_path: Path) -> None:
    sweep = _synthetic_sweep(tmp_path)
    (sweep.trial_dir("plane-fast-s1") / "eval.json").write_text('{"checkpoints": [{"iteration": "x"')
    out = lapp("report", str(sweep.path))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "plane-fast-s1/eval.json" in out.stderr and "damaged or not JSON" in out.stderr
    out = lapp("report", str(tmp_path))
    assert out.returncode == 2 and "not a sweep folder" in out.stderr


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


def test_two_processes_write_one_label_cache_at_once_without_losing_a_reply(tmp_path: Path) -> None:
    writer = textwrap.dedent(f"""
        import sys
        from lapp_cli.labels.cache import CachedReply, ReplyCache
        cache = ReplyCache({str(tmp_path / 'cache')!r})
        for i in range(300):
            msg = [{{"role": "user", "content": f"{{sys.argv[1]}} prompt {{i}}"}}]
            cache.put("m", msg, {{0: CachedReply(f"{{sys.argv[1]}}-{{i}}", 10, 2, 0.001)}})
        cache.close()
        """)
    procs = [subprocess.Popen([sys.executable, "-c", writer, name]) for name in ("a", "b")]
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    from lapp_cli.labels.cache import ReplyCache

    cache = ReplyCache(tmp_path / "cache")
    assert len(cache) == 600
    for name in ("a", "b"):
        for i in (0, 150, 299):
            got = cache.get("m", [{"role": "user", "content": f"{name} prompt {i}"}], [0])
            assert got[0].content == f"{name}-{i}"
    cache.close()


def _open_and_write(folder: Path, n: int, start: threading.Barrier, failures: list[str]) -> None:
    from lapp_cli.labels.cache import CachedReply, ReplyCache

    start.wait()
    try:
        cache = ReplyCache(folder)
        cache.put("m", [{"role": "user", "content": str(n)}], {0: CachedReply(str(n), 1, 1, 0.0)})
        cache.close()
    except Exception as exc:
        failures.append(str(exc))


def test_many_openers_of_a_new_label_cache_wait_for_each_other_instead_of_calling_it_damaged(
        tmp_path: Path) -> None:
    # SQLite answers some first-open races (the switch to WAL, two readers upgrading) with SQLITE_BUSY at once;
    # six connections opening one new file, round after round, meet that race within a few dozen rounds
    from lapp_cli.labels.cache import ReplyCache

    for round_ in range(150):
        folder, start, failures = tmp_path / f"cache{round_}", threading.Barrier(6), []
        threads = [threading.Thread(target=_open_and_write, args=(folder, n, start, failures)) for n in range(6)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert failures == [], f"round {round_}: {failures[0]}"
        cache = ReplyCache(folder)
        assert len(cache) == 6
        cache.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_same_trials_run_on_a_ray_head_on_loopback(tmp_path: Path) -> None:
    ray_cli = Path(sys.executable).parent / "ray"
    assert ray_cli.is_file(), "Ray is a test dependency (pip install -e '.[dev]')"
    port = _free_port()
    token = tmp_path / "ray_token"  # the head and the sweep's driver share a cluster token (Ray's token auth)
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_TOKEN_PATH": str(token)}
    start = subprocess.run([str(ray_cli), "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
                            "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats"],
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
        subprocess.run([str(ray_cli), "stop", "--force"], capture_output=True, timeout=120, env=env)


EXPERIMENTS = sorted((ROOT / "experiments").glob("*.toml"))


@pytest.mark.parametrize("path", EXPERIMENTS, ids=[p.stem for p in EXPERIMENTS])
def test_every_shipped_experiment_is_a_valid_sweep(path: Path) -> None:
    spec = load_sweep(path)
    trials = expand(spec)
    cells = sum(len(s.tasks or spec.sweep.tasks) for s in spec.settings.values())  # a setting may name its tasks
    assert len(trials) == cells * len(spec.sweep.seeds) >= 6
    check_trials(spec, trials, path)  # every task and override resolves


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


def test_a_reward_curve_counts_the_seeds_whose_events_are_left(tmp_path: Path) -> None:
    fast = load_summary([_synthetic_sweep(tmp_path).path])["cells"][0]
    logged = {"a": (np.array([1, 2, 3]), np.array([0.0, 1.0, 2.0])), "b": (np.array([2, 3]), np.array([3.0, 4.0]))}
    runs = dict(zip([s["id"] for s in fast["seeds"]], ["a", "b", None], strict=True))
    for seed in fast["seeds"]:
        seed["run"] = runs[seed["id"]]
    steps, mean, band, seeds = reward_curve(fast, "env", lambda run: {"env": logged[run]} if run else {})
    assert (steps, seeds) == ([2, 3], 2)  # seed 2's run folder is gone: the curve is two seeds', and says so
    assert mean.tolist() == [2.0, 3.0] and band.tolist() == [[1.0, 2.0], [3.0, 4.0]]
    assert reward_curve(fast, "missing", lambda run: {}) is None
