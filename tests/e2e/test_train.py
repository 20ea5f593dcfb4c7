"""The LAPP loop end to end on real MuJoCo, real rsl_rl PPO updates and real labellers: `lapp train` and the
Trainer, ablations, resume after SIGKILL, what the run prints, labelling failures during training."""

from __future__ import annotations

import json
import math
import os
import signal
import sqlite3
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from lapp_backends.pybullet import PybulletBackend

from lapp_cli.io import available_cores
from lapp_cli.labels.cache import cache_key
from lapp_cli.labels.loopback import LoopbackServer
from lapp_cli.pairs import PairSet
from lapp_cli.predictor import PreferenceReward
from lapp_cli.training.loop import Trainer
from lapp_cli.training.run import _new_run
from lapp_cli.training.rundir import RunDir
from lapp_cli.validate import load_task
from tests.conftest import LAPP, ROOT, SMALL, TASKS, make_trainer

torch.set_num_threads(1)

pytestmark = pytest.mark.e2e


def test_full_loop_with_scripted_teacher(tmp_path: Path) -> None:
    trainer = make_trainer(tmp_path)
    seen_models, first_ids = [], None

    def watch(info: dict) -> None:
        nonlocal first_ids
        seen_models.append(trainer.pref_listener.model)
        assert np.isfinite(info["env_reward"]) and np.isfinite(info["pref_reward"])
        if first_ids is None:
            first_ids = set(trainer.dataset.pair_id.tolist())

    trainer.on_iteration = watch
    final = trainer.train()
    assert trainer.iteration == 5
    # initial fit + one refit every 2 iterations
    assert trainer.totals.refits == 1 + 3
    assert len({id(m) for m in seen_models}) >= 3, "the refit predictor was not swapped in"
    # FIFO turnover: capacity 28, 24 initial + 3 x 4 new pairs -> the oldest initial pairs dropped out
    assert len(trainer.dataset) == 28
    assert not first_ids <= set(trainer.dataset.pair_id.tolist())
    assert trainer.dataset.pair_id.max() == 24 + 12 - 1
    checkpoints = sorted(p.name for p in trainer.run.checkpoints.iterdir())
    assert checkpoints == ["000002", "000004", "000006"]
    assert trainer.run.latest_checkpoint() == final
    for name in ("policy.pt", "predictor", "dataset.npz", "trainer.pt", "meta.json"):
        assert (final / name).exists(), name
    assert list(trainer.run.events.glob("events.out.tfevents.*"))
    assert (trainer.run.path / "prompts" / "plane.md").is_file()


@pytest.mark.parametrize("extra", [["preference.enabled=false"], ["preference.sampling=full_process"],
                                   ["preference.predictor=mlp", "preference.mlp_hidden=[32, 32]"],
                                   ["preference.reward_offset=zero_min"]],
                         ids=["ppo_baseline", "full_process", "mlp", "r_p_zero_min"])
def test_baseline_and_ablations_run(tmp_path: Path, extra: list[str]) -> None:
    trainer = make_trainer(tmp_path, "train.iterations=3", *extra)
    final = trainer.train()
    assert trainer.iteration == 2
    if "preference.enabled=false" in extra:
        assert trainer.labeller is None and trainer.pref_listener is None
        assert not (final / "predictor").exists() and not (final / "dataset.npz").exists()
    else:
        assert trainer.totals.refits >= 1 and (final / "predictor").is_dir()
    if "preference.predictor=mlp" in extra:
        assert trainer.pref_listener.model.config.kind == "mlp"
    if "preference.reward_offset=zero_min" in extra:  # the rollout's r_p is >= 0 on the states it was fit on
        model = trainer.pref_listener.model
        features = model.features(trainer.dataset.segments)  # (pairs, 2, T, dim)
        on_data = model.segment_rewards(features.reshape(-1, *features.shape[2:]))
        assert model.offset != 0.0 and float(on_data.min()) == pytest.approx(0.0, abs=1e-5)
        assert PreferenceReward.load(final / "predictor").offset == model.offset


class _ThreadsSeen:
    """An env listener that records how many threads torch had at each env step."""

    def __init__(self) -> None:
        self.seen: set[int] = set()

    def on_step(self, state: dict, dones: torch.Tensor) -> None:
        self.seen.add(torch.get_num_threads())

    def on_reset(self, ids: torch.Tensor) -> None:
        self.seen.add(torch.get_num_threads())


def test_rollout_runs_torch_on_one_thread_and_the_update_on_torch_threads(tmp_path: Path) -> None:
    trainer = make_trainer(tmp_path, "train.iterations=2", "preference.enabled=false", "train.torch_threads=2")
    rollout = _ThreadsSeen()
    trainer.env.listeners.append(rollout)
    update_threads: list[int] = []
    update = trainer.runner.alg.update

    def counted_update() -> dict:
        update_threads.append(torch.get_num_threads())
        return update()

    trainer.runner.alg.update = counted_update
    try:
        trainer.train()
    finally:
        torch.set_num_threads(1)
    assert rollout.seen == {1}, "MuJoCo's threads step the envs: torch must not spin beside them"
    assert update_threads == [min(2, available_cores())] * 2  # never more threads than cores it may run on


def test_loop_labels_through_litellm_over_http(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fake_key = "sk-loopback-fake_key-0123456789abcdef"
    monkeypatch.setenv("LAPP_TEST_KEY", fake_key)
    with LoopbackServer() as server:
        trainer = make_trainer(tmp_path, "train.iterations=4", "llm.labeller=openai/test-model",
                               f"llm.api_base={server.url!r}", "llm.api_key_env=LAPP_TEST_KEY", "llm.samples=3",
                               f"llm.cache={str(tmp_path / 'cache')!r}")
        trainer.train()
        assert len(server.requests) > 0
        assert all(auth == f"Bearer {fake_key}" for auth in server.authorization)
    assert trainer.totals.pairs_labelled == 24 + 2 * 4
    assert trainer.last_batch.agreement is not None  # scripted teacher scored beside the LLM
    for path in [*tmp_path.rglob("*")]:
        if path.is_file():
            assert fake_key.encode() not in path.read_bytes(), path


def test_a_resumed_run_staggers_its_first_episodes_and_a_fresh_one_does_not(tmp_path: Path) -> None:
    trainer = make_trainer(tmp_path, "train.iterations=2", "preference.enabled=false")
    trainer.train()
    assert trainer.env._first_cut is None
    spec = load_task(trainer.run.spec_file, ["train.iterations=3"])
    resumed = Trainer(spec, trainer.run, log=lambda _msg: None)
    resumed.train(resume_from=trainer.run.latest_checkpoint())
    cut = resumed.env._first_cut
    assert cut is not None and len(set(cut.tolist())) > 1 and int(cut.max()) <= resumed.env.max_episode_length


def test_sigkill_then_resume_restores_state_and_pays_nothing_twice(tmp_path: Path) -> None:
    runs, cache = tmp_path / "runs", tmp_path / "cache"
    env = {**os.environ, "LAPP_TEST_KEY": "sk-loopback-test"}
    with LoopbackServer(latency=0.05) as server:
        args = [LAPP, "train", str(TASKS / "plane.toml"), "--run-dir", str(runs)]
        for item in [*SMALL, "train.iterations=40", "train.save_interval=1", "llm.labeller=openai/test-model",
                     f"llm.api_base={server.url!r}", "llm.samples=2", f"llm.cache={str(cache)!r}",
                     "llm.api_key_env=LAPP_TEST_KEY",
                     "preference.background=true"]:
            args += ["--set", item]
        proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                env=env)
        try:
            run_dirs = None
            end = time.time() + 240
            while not run_dirs and time.time() < end:
                run_dirs = list(runs.glob("plane/*/checkpoints/000005"))
                time.sleep(0.2)
            assert run_dirs, proc.stderr.read() if proc.poll() is not None else "no checkpoint 5"
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        run = RunDir(run_dirs[0].parent.parent)
        checkpoint = run.latest_checkpoint()
        assert checkpoint is not None and int(checkpoint.name) >= 5
        paid_before = len(server.requests)
        # Replies received before the kill are in the cache; a request still in flight at the kill never
        # got its reply and is legitimately asked again.
        db = sqlite3.connect(cache / "replies.sqlite")
        cached_before = {row[0] for row in db.execute("SELECT key FROM replies")}
        db.close()
        assert cached_before

        # Restore into a fresh trainer and compare with the files on disk.
        spec = load_task(run.spec_file)
        trainer = Trainer(spec, run, log=lambda _msg: None)
        trainer.restore(checkpoint)
        assert trainer.iteration + 1 == int(checkpoint.name)
        saved = PairSet.load(checkpoint / "dataset.npz")
        np.testing.assert_array_equal(trainer.dataset.pair_id, saved.pair_id)
        np.testing.assert_array_equal(trainer.dataset.label, saved.label)
        policy = torch.load(checkpoint / "policy.pt", weights_only=False)
        opt = trainer.runner.alg.optimizer.state_dict()
        for key, value in policy["optimizer_state_dict"]["state"].items():
            torch.testing.assert_close(opt["state"][key]["exp_avg"], value["exp_avg"], rtol=0, atol=0)
        for key, value in policy["actor_state_dict"].items():
            torch.testing.assert_close(trainer.runner.alg.get_policy().state_dict()[key], value, rtol=0, atol=0)
        from lapp_cli.predictor import PreferenceReward

        x = torch.randn(8, 24, trainer.pref_listener.model.input_dim)
        torch.testing.assert_close(trainer.pref_listener.model.segment_rewards(x),
                                   PreferenceReward.load(checkpoint / "predictor").segment_rewards(x), rtol=0, atol=0)
        trainer.env.close()

        # Resume through the CLI and finish a few more iterations.
        done = int(checkpoint.name) + 3
        out = subprocess.run([LAPP, "train", "--resume", str(run.path), "--iterations", str(done)],
                             cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
        assert out.returncode == 0, out.stderr + out.stdout
        assert f"continuing at iteration {int(checkpoint.name) + 1}" in out.stdout
        assert run.latest_checkpoint().name == f"{done:06d}"
        resumed = server.requests[paid_before:]
        assert resumed, "the resumed run labelled nothing"
        asked = {cache_key("openai/test-model", r["messages"], i) for r in resumed for i in range(r.get("n", 1))}
        assert not asked & cached_before, "a reply already paid for and cached was requested again"


NAN_TERM = '''
import torch
from lapp_cli.rewards import REWARD_TERMS


@REWARD_TERMS.register(requires=("time",))
def nan_after_a_while(state):
    """NaN once an episode is past 0.3 s: a broken reward term."""
    t = state["time"].reshape(-1)
    return torch.where(t > 0.3, torch.full_like(t, float("nan")), torch.zeros_like(t))
'''


def test_a_nan_reward_stops_the_run_with_one_line(tmp_path: Path) -> None:
    """rsl_rl's check_nan runs on every step: a NaN reward is an error naming the iteration, not a policy
    silently trained on NaN."""
    (tmp_path / "broken.py").write_text(NAN_TERM)
    task = tmp_path / "broken.toml"
    task.write_text(f'[task]\nname = "broken"\nextends = "{TASKS / "plane.toml"}"\nplugins = ["broken.py"]\n'
                    "[reward]\nnan_after_a_while = { weight = 1.0 }\n")
    items = [*SMALL, "train.iterations=4", "preference.enabled=false"]
    out = subprocess.run([LAPP, "train", str(task), "--run-dir", str(tmp_path / "runs"),
                          *[a for i in items for a in ("--set", i)]], capture_output=True, text=True, timeout=300)
    assert out.returncode == 1, out.stdout + out.stderr
    assert "Traceback" not in out.stdout + out.stderr
    errors = [line for line in out.stdout.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "NaN" in errors[0] and "iteration " in errors[0], out.stdout


def test_lapp_train_paper_records_the_profile(tmp_path: Path) -> None:
    items = [*SMALL, "train.iterations=2", "preference.layers=1", "preference.embed_dim=16",
             "preference.heads=2", "preference.seq_len=4"]
    out = subprocess.run([LAPP, "train", "plane", "--paper", "--run-dir", str(tmp_path),
                          *[a for item in items for a in ("--set", item)]], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    saved = next(tmp_path.glob("plane/*/spec.toml")).read_text()
    assert 'profile = "paper"' in saved and 'attention = "window"' in saved and 'criteria = "adaptive"' in saved
    assert "heads = 2" in saved  # --set won over the profile's 8


def test_training_smoke_run_on_pybullet(tmp_path: Path) -> None:
    """tests/e2e/test_train.py's small full loop (scripted teacher), 3 iterations, on this backend."""
    spec = load_task(TASKS / "plane.toml", [*SMALL, f"train.run_dir={str(tmp_path / 'runs')!r}",
                                            "sim.backend=pybullet", "train.iterations=3"])
    trainer = Trainer(spec, _new_run(spec), log=lambda _msg: None)
    assert isinstance(trainer.env.backend, PybulletBackend)
    seen: list[dict] = []
    trainer.on_iteration = seen.append
    final = trainer.train()
    assert trainer.iteration == 2 and len(seen) == 3
    assert all(np.isfinite(info["env_reward"]) and np.isfinite(info["pref_reward"]) for info in seen)
    assert trainer.totals.refits == 2  # the initial fit and one refit (every 2 iterations)
    for name in ("policy.pt", "predictor", "dataset.npz", "trainer.pt", "meta.json"):
        assert (final / name).exists(), name


def sets(items: list[str]) -> list[str]:
    return [arg for item in items for arg in ("--set", item)]


def lapp(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)


# --- 6. labelling failures during training are visible ------------------------------------------------


def fail_after(ok: int, fault: object = ("status", 429, {})) -> LoopbackServer:
    """A server that answers the first ``ok`` requests, then fails every one (default: rate limits, HTTP 429;
    ``"hang"``: never answers, so each request times out)."""
    server = LoopbackServer()
    server.faults.extend([None] * ok + [fault] * 100)
    return server


def llm_settings(server: LoopbackServer, tmp_path: Path) -> list[str]:
    return ["llm.labeller=openai/test-model", f"llm.api_base={server.url!r}", "llm.api_key_env=LAPP_TEST_KEY",
            "llm.samples=1", "llm.retries=0", "llm.timeout_s=5", f"llm.cache={str(tmp_path / 'cache')!r}",
            "preference.relabel_interval=1"]


INITIAL_PROMPTS = math.ceil(24 / 5)  # preference.initial_pairs / prompt.pairs_per_prompt: answered


def test_failed_relabel_rounds_are_counted_and_stop_the_run(tmp_path: Path) -> None:
    env = {**os.environ, "LAPP_TEST_KEY": "sk-loopback-fake"}
    with fail_after(INITIAL_PROMPTS) as server:
        out = lapp("train", str(TASKS / "plane.toml"), "--run-dir", str(tmp_path / "runs"),
                   *sets([*SMALL, *llm_settings(server, tmp_path), "train.iterations=6", "train.save_interval=6",
                          "llm.max_failed_rounds=2", "llm.on_failure='stop'"]), env=env)
    assert out.returncode == 1, out.stderr + out.stdout
    assert "2 labelling rounds in a row gave no usable label" in out.stdout
    assert "relabel after iteration 1: 2 pairs, 0 usable, 2 dropped" in out.stdout
    assert "1 failed requests, 1 failed prompts" in out.stdout and "HTTP 429" in out.stdout
    assert "labels 24 (2 dropped, 1 failed requests, 1 failed prompts, 1 failed rounds in a row)" in out.stdout
    assert "cost unknown" in out.stdout and "$0.0000" not in out.stdout
    (run_path,) = (tmp_path / "runs" / "plane").iterdir()
    run = RunDir(run_path)
    assert "checkpoint written: " + str(run.checkpoints / "000002") in out.stdout
    meta = json.loads((run.checkpoints / "000002" / "meta.json").read_text())
    assert (meta["request_errors"], meta["failed_prompts"], meta["dropped"], meta["labels_usable"]) == (2, 2, 4, 24)
    assert meta["failed_rounds_in_a_row"] == 2 and meta["cost_usd"] is None and meta["cost_known"] is False
    from lapp_cli.evaluation.plots import read_scalars

    scalars = read_scalars(run.events)
    assert scalars["labels/request_errors"][1][-1] == 2 and scalars["labels/dropped"][1][-1] == 4
    assert scalars["labels/failed_prompts"][1][-1] == 2 and "llm/cost_usd" not in scalars


@pytest.mark.parametrize("fault", [("status", 429, {}), "hang"], ids=["rate-limited", "timed-out"])
def test_failed_rounds_warn_and_training_goes_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 fault: object) -> None:
    monkeypatch.setenv("LAPP_TEST_KEY", "sk-loopback-fake")
    logged: list[str] = []
    with fail_after(INITIAL_PROMPTS, fault) as server:
        spec = load_task(TASKS / "plane.toml", [*SMALL, *llm_settings(server, tmp_path), "train.iterations=3",
                                                "train.save_interval=3", "llm.max_failed_rounds=2",
                                                "llm.timeout_s=0.5", f"train.run_dir={str(tmp_path / 'runs')!r}"])
        trainer = Trainer(spec, _new_run(spec), log=logged.append)
        final = trainer.train()
    warned = [line for line in logged if line.startswith("warning: ")]
    assert len(warned) == 2 and "2 labelling rounds in a row" in warned[0] and "3 labelling" in warned[1]
    assert trainer.totals.refits == 1  # failed rounds keep the predictor: no refit on the same data
    meta = json.loads((final / "meta.json").read_text())
    assert meta["iteration"] == 3 and meta["failed_rounds"] == 3 and meta["request_errors"] == 3
    expected = "Timeout" if fault == "hang" else "HTTP 429"
    assert any("labelling: " in line and expected in line for line in logged), logged


def test_a_tiny_run_shows_the_initial_round_by_name_and_each_fit(tmp_path: Path) -> None:
    """A real 2-iteration run, its output piped: the initial labels and fit, the refit, no iteration -1, and a
    handful of plain lines (no redraws)."""
    items = [*SMALL, "train.iterations=2"]
    out = subprocess.run([LAPP, "train", str(TASKS / "plane.toml"), "--run-dir", str(tmp_path / "runs"),
                          *[a for i in items for a in ("--set", i)]], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.splitlines()
    assert "iteration -1" not in out.stdout and " -1:" not in out.stdout
    assert "\r" not in out.stdout and "\x1b" not in out.stdout
    assert any(line.startswith("initial labels: 24 pairs in ") for line in lines), out.stdout
    assert any(line.startswith("initial fit: 3/3 members in ") and "epochs " in line and "member val acc " in line
               for line in lines), out.stdout
    assert any(line.startswith("initial round: 24 pairs, 24 usable") for line in lines), out.stdout
    assert any(line.startswith("refit after iteration 2: 3/3 members in ") for line in lines), out.stdout
    assert any(line.startswith("relabel after iteration 2: 4 pairs") for line in lines), out.stdout
    assert len(lines) <= 12, out.stdout


def test_iteration_timings_start_after_the_initial_round_and_split_off_relabel_waits(tmp_path: Path) -> None:
    spec = load_task(TASKS / "plane.toml", [*SMALL, "train.iterations=4", f"train.run_dir={str(tmp_path)!r}"])
    infos: list[dict[str, Any]] = []
    seen: list[float] = []
    trainer = Trainer(spec, _new_run(spec), on_iteration=lambda info: (infos.append(info),
                                                                      seen.append(time.perf_counter())),
                      log=lambda _msg: None)
    started = time.perf_counter()
    trainer.train()
    rounds = [r for info in infos for r in info["rounds"]]
    initial = rounds[0]
    assert initial["iteration"] == -1  # stored as before: older runs' files read the same
    # the first iteration's span begins after the initial round's fit
    assert infos[0]["iteration_s"] <= seen[0] - started - initial["fit_seconds"]
    assert infos[0]["relabel_wait_s"] == 0.0 and infos[2]["relabel_wait_s"] == 0.0
    # inline refits after iterations 2 and 4 (indices 1 and 3): the loop waited for each
    refit = next(r for r in rounds if r["iteration"] == 1)
    assert infos[1]["relabel_wait_s"] >= refit["fit_seconds"] > 0
    assert infos[1]["iteration_s"] > infos[1]["relabel_wait_s"]
    # two rounds still ahead after iteration 1, one after 2 and 3, none after the last
    assert infos[0]["relabel_eta_s"] > infos[1]["relabel_eta_s"] > 0
    assert infos[3]["relabel_eta_s"] == 0.0
    assert np.isfinite([i["iteration_s"] for i in infos]).all()
