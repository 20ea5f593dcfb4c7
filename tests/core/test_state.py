"""Robot families: the state schema is data next to the robot description (the Go2's legged family, a
fixed-base two-link arm of tests/data/arm), and the named state follows the physics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from lapp_cli.env import TaskEnv
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task


def tip(q: np.ndarray) -> np.ndarray:
    """Forward kinematics of arm.xml: base at z 0.1, two 0.2 m links turning about z."""
    a, b = q[:, 0], q[:, 0] + q[:, 1]
    return np.stack([0.2 * np.cos(a) + 0.2 * np.cos(b), 0.2 * np.sin(a) + 0.2 * np.sin(b),
                     np.full_like(a, 0.1)], axis=1)


@pytest.mark.unit
def test_the_go2_schema_is_the_legged_family_file() -> None:
    go2 = schema_for("go2")
    assert go2.name == "legged" and go2.base == "floating" and go2.source.name == "legged.family.toml"
    assert go2["feet_contacts"].shape == (4,) and go2["feet_contacts"].labels == ("FL", "FR", "RL", "RR")
    assert go2["joint_pos"].shape == (12,) and go2["joint_pos"].labels[:3] == ("FL_hip", "FL_thigh", "FL_calf")
    assert go2["feet_contact_forces"].shape == (4, 3)
    assert "(FL FR RL RR)" in go2["feet_heights"].description  # "{feet}" filled from the robot's feet


@pytest.mark.integration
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
