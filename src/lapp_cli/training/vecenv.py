"""rsl_rl's VecEnv over a TaskEnv, adding beta * r_p to the env reward when a preference reward is set.

The env computes on its backend's device (``env.device``); ``device`` is where PPO runs.  Observations,
rewards and dones move from the one to the other here, once per step, and only when the two differ.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

if TYPE_CHECKING:
    from lapp_cli.env import TaskEnv


class PreferenceTerm(Protocol):
    """Anything that gives r_p (num_envs,) for the step the env's listeners just saw."""

    beta: float

    def last_reward(self) -> torch.Tensor: ...


class LappVecEnv(VecEnv):
    def __init__(self, env: TaskEnv, preference: PreferenceTerm | None = None, device: str = "cpu") -> None:
        self.env = env
        self.preference = preference
        self.num_envs = env.num_envs
        self.num_actions = env.num_actions
        self.max_episode_length = env.max_episode_length
        self.episode_length_buf = env.episode_length
        self.device = device  # rsl_rl reads the name
        self._ppo_device = torch.device(device)
        self.cfg: dict[str, Any] = {"task": env.spec.task.name}
        ppo = env.spec.ppo
        self.reward_scale = ppo.reward_scale * (env.dt if ppo.scale_by_dt else 1.0)
        self.clip_env_reward = ppo.only_positive_env_reward
        # on the env's device: the rewards of a step are kept where the env computed them
        self.last_env_reward = torch.zeros(self.num_envs, device=env.device)
        self.last_pref_reward = torch.zeros(self.num_envs, device=env.device)

    def _obs(self, obs: torch.Tensor, critic: torch.Tensor) -> TensorDict:
        return TensorDict({"policy": self._to_ppo(obs), "critic": self._to_ppo(critic)},
                          batch_size=[self.num_envs], device=self.device)

    def _to_ppo(self, x: torch.Tensor) -> torch.Tensor:
        """The env -> PPO device move, the one crossing per step (nothing when they are the same device)."""
        return x if x.device == self._ppo_device else x.to(self._ppo_device)

    def get_observations(self) -> TensorDict:
        return self._obs(*self.env.observations())

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        out = self.env.step(actions)
        reward = out.reward
        log = dict(out.log)
        self.last_env_reward = reward
        if self.clip_env_reward:
            reward = reward.clamp(min=0.0)
        if self.preference is not None:
            r_p = self.preference.last_reward().to(reward.device)
            self.last_pref_reward = r_p
            reward = reward + self.preference.beta * r_p
            log["/reward/preference_step_mean"] = r_p.mean()
        log["/reward/env_step_mean"] = out.reward.mean()
        extras = {"time_outs": self._to_ppo(out.time_outs), "log": log}
        reward = reward * self.reward_scale if self.reward_scale != 1.0 else reward
        return (self._obs(out.obs, out.critic_obs), self._to_ppo(reward), self._to_ppo(out.dones), extras)
