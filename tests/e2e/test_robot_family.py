"""A robot that is not Go2-shaped (a fixed-base two-link arm reaching a goal, tests/data/arm) trained,
evaluated and checked by lapp as it is; what its family lacks is one error per key."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from lapp_cli.state import FamilyFileError, schema_for
from tests.conftest import LAPP

pytestmark = pytest.mark.e2e


TINY = ["train.iterations=2", "preference.initial_pairs=24", "preference.dataset_size=28",
        "preference.ensemble_size=2", "preference.keep=2", "preference.n_min=2", "preference.n_max=3",
        "preference.background=false", "preference.layers=1", "preference.embed_dim=16", "preference.heads=2",
        "ppo.actor_hidden=[32, 32]", "ppo.critic_hidden=[32, 32]", "ppo.num_steps_per_env=12",
        "ppo.num_mini_batches=2"]


def lapp(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=cwd, capture_output=True, text=True, timeout=300)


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
