"""Warm starts (`lapp train --init-from RUN[:CHECKPOINT]`) on real MuJoCo runs and real rsl_rl checkpoints."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from lapp_cli.io import load_tensors
from lapp_cli.training.loop import Trainer
from lapp_cli.training.run import _new_run
from lapp_cli.training.rundir import RunDir
from lapp_cli.validate import load_task
from tests.conftest import LAPP, ROOT, SMALL, TASKS

pytestmark = [pytest.mark.e2e, pytest.mark.xdist_group("init_from_source")]


def _spec(tmp_path: Path, *extra: str, task: str = "plane.toml"):
    return load_task(TASKS / task, [*SMALL, f"train.run_dir={str(tmp_path / 'runs')!r}", *extra])


@pytest.fixture(scope="module")
def source_run(tmp_path_factory: pytest.TempPathFactory) -> RunDir:
    """A trained plane run with checkpoints after 2 and 4 iterations."""
    tmp = tmp_path_factory.mktemp("source")
    spec = _spec(tmp, "train.iterations=4")
    trainer = Trainer(spec, _new_run(spec), log=lambda _msg: None)
    trainer.train()
    return trainer.run


def _lapp(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def _small_sets(run_dir: Path) -> list[str]:
    return [arg for item in SMALL for arg in ("--set", item)] + ["--run-dir", str(run_dir)]


def test_the_new_policy_starts_as_the_source_checkpoint_with_a_fresh_critic_and_optimizer(
        tmp_path: Path, source_run: RunDir) -> None:
    spec = _spec(tmp_path, f"train.init_from={str(source_run.path) + ':2'!r}")
    trainer = Trainer(spec, _new_run(spec), log=lambda _msg: None)
    try:
        trainer.init_from_source()
        saved = load_tensors(source_run.checkpoint(2) / "policy.pt", "policy")
        later = load_tensors(source_run.checkpoint(4) / "policy.pt", "policy")
        actor = trainer.runner.alg.get_policy().state_dict()
        for name, value in saved["actor_state_dict"].items():
            assert torch.equal(actor[name], value), name
        # checkpoint 2 was taken, not the newest: the weights differ from checkpoint 4's
        assert any(not torch.equal(actor[n], v) for n, v in later["actor_state_dict"].items())
        critic = trainer.runner.alg.critic.state_dict()
        assert any(not torch.equal(critic[n], v) for n, v in saved["critic_state_dict"].items())
        assert trainer.runner.alg.optimizer.state_dict()["state"] == {}  # no Adam moments carried over
        assert trainer.iteration == -1
    finally:
        trainer.env.close()


def test_init_critic_copies_the_critic_too(tmp_path: Path, source_run: RunDir) -> None:
    spec = _spec(tmp_path, f"train.init_from={str(source_run.path)!r}", "train.init_critic=true")
    trainer = Trainer(spec, _new_run(spec), log=lambda _msg: None)
    try:
        trainer.init_from_source()
        saved = load_tensors(source_run.checkpoint(4) / "policy.pt", "policy")  # no checkpoint named: the newest
        critic = trainer.runner.alg.critic.state_dict()
        for name, value in saved["critic_state_dict"].items():
            assert torch.equal(critic[name], value), name
    finally:
        trainer.env.close()


def test_a_warm_started_run_counts_from_zero_with_its_own_predictor_and_dataset(
        tmp_path: Path, source_run: RunDir) -> None:
    out = _lapp("train", "plane", "--init-from", f"{source_run.path}:4", *_small_sets(tmp_path / "runs"),
                "--iterations", "2", "--seed", "3")
    assert out.returncode == 0, out.stderr + out.stdout
    assert f"initialised the actor (a fresh critic) from {source_run.path.resolve()}:4" in out.stdout
    (run_path,) = (tmp_path / "runs" / "plane").iterdir()
    run = RunDir(run_path)
    spec = load_task(run.spec_file, from_run=True)
    assert spec.train.init_from == f"{source_run.path.resolve()}:4"  # the source, as resolved at the start
    assert [p.name for p in run.checkpoint_folders()] == ["000002"]  # iteration 0, not the source's 4
    new = json.loads((run.checkpoint(2) / "meta.json").read_text())
    old = json.loads((source_run.checkpoint(4) / "meta.json").read_text())
    # its own labels only: the 24 initial pairs and one round of 2 iterations x 2 pairs
    assert new["pairs_labelled"] == 24 + 4 and old["pairs_labelled"] > new["pairs_labelled"]
    assert new["refits"] == 2
    assert old["env_steps"] - new["env_steps"] == 2 * 16 * 12  # the same initial rollout, 2 iterations fewer


def test_a_policy_that_does_not_fit_is_refused_with_one_line_and_no_run_folder(
        tmp_path: Path, source_run: RunDir) -> None:
    out = _lapp("train", "plane", "--init-from", str(source_run.path), *_small_sets(tmp_path / "runs"),
                "--set", "observation.policy.base_lin_vel.scale=1.0", "--set", "ppo.actor_hidden=[64, 64]")
    assert out.returncode == 2
    assert "Traceback" not in out.stderr + out.stdout
    lines = [line for line in (out.stderr + out.stdout).splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: --init-from: train.init_from: the policy of"), lines
    assert "observation.policy.base_lin_vel scale is 2 in the source, 1 here" in lines[0]
    assert "ppo.actor_hidden is [32, 32] in the source, [64, 64] here" in lines[0]
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(("which", "expected"), [("{run}:7", "no checkpoint 7 (have: 2, 4)"),
                                                 ("{run}/nowhere", "does not exist")])
def test_a_missing_source_is_one_clear_error(tmp_path: Path, source_run: RunDir, which: str, expected: str) -> None:
    out = _lapp("train", "plane", "--init-from", which.format(run=source_run.path), *_small_sets(tmp_path / "runs"))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "train.init_from" in out.stderr and expected in out.stderr, out.stderr


@pytest.mark.parametrize("damage", ["truncated", "no_actor"])
def test_a_damaged_source_checkpoint_is_one_line_and_leaves_no_run_folder(
        tmp_path: Path, source_run: RunDir, damage: str) -> None:
    copy = tmp_path / "shared" / source_run.path.name
    shutil.copytree(source_run.path, copy)
    policy = RunDir(copy).checkpoint(4) / "policy.pt"
    if damage == "truncated":
        policy.write_bytes(policy.read_bytes()[:200])
    else:
        torch.save({"critic_state_dict": {}, "iter": 4}, policy)
    out = _lapp("train", "plane", "--init-from", f"{copy}:4", *_small_sets(tmp_path / "runs"))
    assert out.returncode == 2 and "Traceback" not in out.stderr + out.stdout
    lines = [line for line in (out.stderr + out.stdout).splitlines() if line.strip()]
    assert len(lines) == 1 and "policy.pt" in lines[0], lines
    assert ("truncated, damaged" if damage == "truncated" else "no 'actor_state_dict'") in lines[0]
    assert not (tmp_path / "runs").exists()


def test_init_from_and_resume_together_are_refused(tmp_path: Path, source_run: RunDir) -> None:
    out = _lapp("train", "--resume", str(source_run.path), "--init-from", str(source_run.path))
    assert out.returncode == 2 and "--init-from: starts a new run" in out.stderr, out.stderr


def test_a_plane_policy_fine_tunes_on_the_slippery_bouncy_transfer_floor(tmp_path: Path, source_run: RunDir) -> None:
    spec = _spec(tmp_path, f"train.init_from={str(source_run.path)!r}", "train.iterations=2",
                 task="plane_transfer.toml")
    trainer = Trainer(spec, _new_run(spec), log=lambda _msg: None)
    model, feet = trainer.env.backend.model, trainer.env.backend._foot_geoms
    plane = load_task(TASKS / "plane.toml")
    # the paper's ground (0.01, 0.9) averaged with the robot's materials (1.0, 0), as PhysX combines them
    assert spec.sim.terrain.friction == pytest.approx((1.0 + 0.01) / 2)
    assert spec.sim.terrain.restitution == pytest.approx((0.0 + 0.9) / 2)
    assert model.geom_friction[feet, 0] == pytest.approx(0.505)  # the feet slide half as well ...
    assert (model.geom_solref[feet] < 0).all()  # ... and bounce: the direct (-stiffness, -damping) form
    assert plane.sim.terrain.friction == 1.0 and plane.sim.terrain.restitution == 0.0
    final = trainer.train()
    assert final.name == "000002" and trainer.iteration == 1
