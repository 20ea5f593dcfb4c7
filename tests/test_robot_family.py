"""Robot families: the state schema is data next to the robot description, so a robot that is not Go2-shaped
(a fixed-base two-link arm reaching a goal, tests/data/arm) is trained, evaluated and checked by lapp as it is."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from lapp_cli.env import TaskEnv
from lapp_cli.state import FamilyFileError, schema_for
from lapp_cli.validate import load_task

from .conftest import LAPP

ARM = Path(__file__).resolve().parent / "data" / "arm"
TINY = ["train.iterations=2", "preference.initial_pairs=24", "preference.dataset_size=28",
        "preference.ensemble_size=2", "preference.keep=2", "preference.n_min=2", "preference.n_max=3",
        "preference.background=false", "preference.layers=1", "preference.embed_dim=16", "preference.heads=2",
        "ppo.actor_hidden=[32, 32]", "ppo.critic_hidden=[32, 32]", "ppo.num_steps_per_env=12",
        "ppo.num_mini_batches=2"]


@pytest.fixture
def arm(tmp_path: Path) -> Path:
    shutil.copytree(ARM, tmp_path / "arm")
    return tmp_path / "arm"


def lapp(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def tip(q: np.ndarray) -> np.ndarray:
    """Forward kinematics of arm.xml: base at z 0.1, two 0.2 m links turning about z."""
    a, b = q[:, 0], q[:, 0] + q[:, 1]
    return np.stack([0.2 * np.cos(a) + 0.2 * np.cos(b), 0.2 * np.sin(a) + 0.2 * np.sin(b),
                     np.full_like(a, 0.1)], axis=1)


def test_the_go2_schema_is_the_legged_family_file() -> None:
    go2 = schema_for("go2")
    assert go2.name == "legged" and go2.base == "floating" and go2.source.name == "legged.family.toml"
    assert go2["feet_contacts"].shape == (4,) and go2["feet_contacts"].labels == ("FL", "FR", "RL", "RR")
    assert go2["joint_pos"].shape == (12,) and go2["joint_pos"].labels[:3] == ("FL_hip", "FL_thigh", "FL_calf")
    assert go2["feet_contact_forces"].shape == (4, 3)
    assert "(FL FR RL RR)" in go2["feet_heights"].description  # "{feet}" filled from the robot's feet


def test_arm_state_is_its_family_schema_and_follows_the_physics(arm: Path) -> None:
    spec = load_task(arm / "reach.toml", ["sim.num_envs=4"])
    env = TaskEnv(spec, obs_noise=False)
    try:
        family = env.schema
        assert family.name == "reach" and family.base == "fixed"
        assert set(env.state) == set(family) and "base_lin_vel" not in env.state and "command" not in env.state
        assert env.num_actions == 2 and env.observations()[0].shape == (4, 2 + 2 + 3 + 2)
        goal = env.state["tip_to_goal"] + torch.from_numpy(tip(env.state["joint_pos"].numpy()).astype(np.float32))
        lo, hi = np.array([0.1, -0.3, 0.1]), np.array([0.35, 0.3, 0.1])  # reach.family.toml's goal box
        assert ((goal.numpy() >= lo - 1e-5) & (goal.numpy() <= hi + 1e-5)).all()
        assert len({tuple(np.round(g, 4)) for g in goal.numpy()}) == 4  # each env draws its own goal
        action = torch.tensor([[1.0, -1.0]]).repeat(4, 1)  # PD target = default + 0.25 * action
        for _ in range(100):  # 2 s
            step = env.step(action)
        assert not step.terminated.any()  # a fixed base has no fall to end on
        target = np.array([0.0, 0.5]) + 0.25 * np.array([1.0, -1.0])
        np.testing.assert_allclose(env.state["joint_pos"].numpy(), np.tile(target, (4, 1)), atol=0.05)
        # the fingertip is where the kinematics put it: the state is read from the simulator, not made up
        np.testing.assert_allclose((goal - env.state["tip_to_goal"]).numpy(), tip(env.state["joint_pos"].numpy()),
                                   atol=1e-4)
    finally:
        env.close()


def test_arm_trains_two_iterations_with_the_scripted_teacher_and_evaluates(arm: Path) -> None:
    args = ["train", "reach.toml", "--run-dir", str(arm / "runs"), *[a for s in TINY for a in ("--set", s)]]
    out = lapp(*args, cwd=arm)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "24 usable" in out.stdout and "it 2/2" in out.stdout
    run = next((arm / "runs" / "reach").iterdir())
    assert (run / "checkpoints" / "000002" / "meta.json").is_file()
    env = {"LAPP_TRUST_PLUGINS": "1"}  # the run names the task's plug-in file
    shown = subprocess.run([LAPP, "eval", str(run), "--metric", "goal_distance,fall_rate", "--episodes", "4"],
                           cwd=arm, capture_output=True, text=True, timeout=300,
                           env={**__import__("os").environ, **env})
    assert shown.returncode == 0, shown.stdout + shown.stderr
    assert "goal_distance" in shown.stdout and "fall_rate" in shown.stdout


def test_what_the_family_lacks_is_one_error_per_key(arm: Path) -> None:
    text = (arm / "reach.toml").read_text()
    text = text.replace("[sim.commands]", "[sim.randomization]\nfriction = [0.5, 1.0]\n\n[sim.termination]\n"
                        "max_pitch = 1.0\n\n[sim.entities.goall]\nlow = [0, 0, 0]\nhigh = [0, 0, 0]\n\n[sim.commands]")
    text = text.replace("goal_distance = { weight = -1.0, order = 10 }",
                        "goal_distance = { weight = -1.0, order = 10 }\nfoot_slip = { weight = -1.0, order = 20 }")
    text = text.replace("tip_to_goal = { decimals = 2, order = 10 }",
                        "tip_to_goal = { decimals = 2, order = 10 }\nbase_height = { order = 20 }")
    (arm / "bad.toml").write_text(text)
    (arm / "reach.md").write_text((arm / "reach.md").read_text() + "\nCommands lie in {{command_vx_range}}.\n")
    out = lapp("tasks", "validate", "bad.toml", cwd=arm)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    for key in ("sim.entities.goall", "sim.randomization.friction", "sim.termination.max_pitch",
                "teacher.criteria.foot_slip.metric", "state.llm.base_height"):
        assert sum(key in line for line in lines) == 1, (key, lines)
    assert any("reach.md" in line and "command_vx_range" in line for line in lines), lines
    assert len(lines) == 6, lines


def test_a_robot_file_without_its_family_or_on_pybullet_is_refused(arm: Path) -> None:
    (arm / "reach.family.toml").rename(arm / "elsewhere.toml")
    out = lapp("tasks", "validate", "reach.toml", cwd=arm)
    assert out.returncode == 2 and "sim.robot" in out.stderr and "reach.family.toml" in out.stderr, out.stderr
    (arm / "elsewhere.toml").rename(arm / "reach.family.toml")
    (arm / "pb.toml").write_text((arm / "reach.toml").read_text().replace('robot = "arm.toml"',
                                                                          'robot = "arm.toml"\nbackend = "pybullet"'))
    out = lapp("tasks", "validate", "pb.toml", cwd=arm)
    assert out.returncode == 2 and "sim.robot" in out.stderr and "runs on mujoco" in out.stderr, out.stderr


@pytest.mark.parametrize(("edit", "message"), [
    (lambda s: s.replace('source = "site_to_entity"', 'source = "site_too"'), "is not one of"),
    (lambda s: s.replace('target = "tip>goal"', 'target = "tip>gaol"'), "no entity 'gaol'"),
    (lambda s: s.replace('shape = ["joints"]\nunit = "rad"\n', 'shape = ["hands"]\nunit = "rad"\n', 1),
     "unknown group 'hands'"),
    (lambda s: s.replace('base = "fixed"', 'base = "hovering"'), "family.base must be one of"),
])
def test_a_broken_family_file_names_the_file_and_key(arm: Path, edit: object, message: str) -> None:
    family = arm / "reach.family.toml"
    family.write_text(edit(family.read_text()))  # type: ignore[operator]
    with pytest.raises(FamilyFileError, match=message):
        schema_for.__wrapped__(str(arm / "arm.toml"))
    out = lapp("tasks", "validate", "reach.toml", cwd=arm)
    assert out.returncode == 2 and "Traceback" not in out.stderr and message.split("'")[0] in out.stderr
    assert "reach.family.toml" in out.stderr, out.stderr
