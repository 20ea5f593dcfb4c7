"""LappVecEnv: the reward PPO sees, scaled by the policy step and clipped when asked."""

from __future__ import annotations

import pytest
import torch

from lapp_cli.validate import load_task
from tests.conftest import TASKS

pytestmark = pytest.mark.integration


@pytest.mark.parametrize(("scale_by_dt", "clip"), [(True, False), (False, False), (True, True)])
def test_ppo_sees_the_env_reward_scaled_by_the_policy_step_and_clipped_when_asked(scale_by_dt: bool,
                                                                                  clip: bool) -> None:
    from lapp_cli.env import TaskEnv
    from lapp_cli.training.vecenv import LappVecEnv

    # a standing robot under a large constant penalty per step: r_E < 0 on every step
    spec = load_task(TASKS / "plane.toml", ["sim.num_envs=3", "reward.torques.weight=-1.0",
                                            f"ppo.scale_by_dt={str(scale_by_dt).lower()}",
                                            f"ppo.only_positive_env_reward={str(clip).lower()}"])
    env = TaskEnv(spec, obs_noise=False)
    try:
        vec = LappVecEnv(env, None)
        _, reward, _, _ = vec.step(torch.zeros(3, 12))
        r_e = vec.last_env_reward
        assert (r_e < 0).all()  # torques hold the stance: a penalty
        expected = r_e.clamp(min=0) if clip else r_e
        torch.testing.assert_close(reward, expected * (spec.sim.policy_dt if scale_by_dt else 1.0))
    finally:
        env.close()
