"""Warm starts: the layouts compared term by term, and the checkpoint after the last colon."""

from __future__ import annotations

import pytest

from lapp_cli.training.init_from import layout_differences, split_source
from lapp_cli.validate import load_task
from tests.conftest import TASKS

pytestmark = pytest.mark.unit


def test_layouts_are_compared_term_by_term() -> None:
    plane = load_task(TASKS / "plane.toml")
    assert layout_differences(load_task(TASKS / "jump.toml"), load_task(TASKS / "backflip.toml"), critic=True) == []
    assert layout_differences(plane, load_task(TASKS / "plane.toml", ["observation.policy.actions.order=5"]),
                              critic=False) == ["observation.policy order differs (source: base_lin_vel, "
                                                "base_ang_vel, projected_gravity, command, joint_pos_rel, "
                                                "joint_vel, actions; here: actions, base_lin_vel, base_ang_vel, "
                                                "projected_gravity, command, joint_pos_rel, joint_vel)"]
    dropped = load_task(TASKS / "plane.toml", ["observation.policy.base_lin_vel.enabled=false",
                                               "sim.control.action_scale=0.5"])
    assert layout_differences(plane, dropped, critic=False) == [
        "sim.control.action_scale is 0.25 in the source, 0.5 here (the 12 actions would mean other joint targets)",
        "observation.policy terms differ (the source also has base_lin_vel)"]
    crouched = load_task(TASKS / "plane.toml", ["sim.init.default_joint_pos.calf=-1.6", "sim.control.clip_actions=5"])
    assert layout_differences(plane, crouched, critic=False) == [
        "sim.control.clip_actions is 100 in the source, 5 here",
        "sim.init.default_joint_pos differs for FL_calf_joint, FR_calf_joint, RL_calf_joint, RR_calf_joint "
        "(actions and joint_pos_rel are offsets from it)"]
    critic_only = load_task(TASKS / "plane.toml", ["ppo.critic_hidden=[64]"])
    assert layout_differences(plane, critic_only, critic=False) == []
    assert layout_differences(plane, critic_only, critic=True) == [
        "ppo.critic_hidden is [256, 128, 64] in the source, [64] here"]


def test_a_source_names_its_checkpoint_after_the_last_colon() -> None:
    assert split_source("runs/jump/2026-12-15_0:250") == ("runs/jump/2026-12-15_0", "250")
    assert split_source("runs/jump/a:b") == ("runs/jump/a:b", "latest")
    assert split_source("runs/jump/run") == ("runs/jump/run", "latest")
    assert split_source("runs/jump/run:latest") == ("runs/jump/run", "latest")
