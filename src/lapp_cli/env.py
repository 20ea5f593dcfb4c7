"""A task's environment: simulator backend + policy observation + env reward, from one TaskSpec.

Per policy step (the order matters):
1. the backend steps physics and refreshes the named state (finished envs are flagged, not yet reset);
2. the env reward is computed on that state, and every listener sees it (segment capture, the preference
   reward's history windows) — so the last step of an episode is rewarded and recorded as it happened;
3. finished envs are reset, listeners are told which, and the observation is built from the new state.

Device: the backend declares where its named state lives (``backend.device``; "cpu" for a backend that
does not say).  Everything the env keeps per step (episode lengths, observation noise, the reset ids) is on
that device, so nothing is copied to the host and back on the step path; actions are moved to it once.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

from lapp_backends import load_backend_class

from lapp_cli.observations import ObservationBuilder
from lapp_cli.rewards import REWARD_TERMS
from lapp_cli.rewards.compose import RewardComposer
from lapp_cli.segments import capture_names
from lapp_cli.spec.models import TERMINATION_READS
from lapp_cli.state import schema_for

if TYPE_CHECKING:
    import torch
    from torch import Tensor

    from lapp_cli.spec.models import TaskSpec


def task_reads(spec: TaskSpec) -> list[str]:
    """Every state entry a training run of ``spec`` reads: observations, env-reward terms, the LLM's and
    the predictor's variables, the scripted teacher's metrics, the terminations and the action."""
    obs = spec.observation
    names = [t.name for t in (*obs.policy, *(obs.critic or []))] + capture_names(spec)
    for term in spec.reward:
        names += REWARD_TERMS.get(term).requires
    term, family = spec.sim.termination, schema_for(spec.sim.robot)  # a condition applies where the family has it
    names += [needs for key, needs in TERMINATION_READS.items()
              if getattr(term, key) not in (None, False) and needs in family]
    return list(dict.fromkeys([*names, "actions"]))


def backend_device(backend: Any) -> torch.device:
    """The device a backend's named state lives on: its ``device`` attribute, "cpu" when it has none."""
    import torch

    return torch.device(getattr(backend, "device", "cpu"))


class StepListener(Protocol):
    def on_step(self, state: dict[str, Tensor], dones: Tensor) -> None: ...

    def on_reset(self, ids: Tensor) -> None: ...


@dataclass
class EnvStep:
    obs: Tensor
    critic_obs: Tensor
    reward: Tensor  # env reward r_E (num_envs,)
    terminated: Tensor
    time_outs: Tensor
    log: dict[str, Any] = field(default_factory=dict)  # finished-episode sums, counters

    @property
    def dones(self) -> Tensor:
        return self.terminated | self.time_outs


class TaskEnv:
    def __init__(self, spec: TaskSpec, device: str | None = None, obs_noise: bool = True,
                 backend_factory: Callable[..., Any] | None = None, reads: Collection[str] | None = None) -> None:
        """``device``: None takes the backend's; a device given must be the backend's (``ValueError`` if
        not: move tensors to another device above the env, as ``LappVecEnv`` does for the policy).
        ``reads``: the state entries the backend keeps and fills (``task_reads(spec)`` for training; None:
        all of the robot family's, as evaluation wants)."""
        import torch
        self.spec = spec
        self.schema = schema_for(spec.sim.robot)  # the robot family's named state
        factory = backend_factory or load_backend_class(spec.sim.backend)
        kwargs: dict[str, Any] = {} if device is None else {"device": device}
        if reads is not None and "reads" in inspect.signature(factory).parameters:
            kwargs["reads"] = reads  # a backend that does not take it fills everything: the same values
        self.backend = factory(spec.sim, **kwargs)
        self.device = backend_device(self.backend)
        if device is not None and torch.device(device) != self.device:
            self.backend.close()
            raise ValueError(f"TaskEnv device {device!r} differs from the backend's ({self.device}); leave it "
                             "out to use the backend's device")
        self.num_envs: int = self.backend.num_envs
        self.num_actions: int = self.backend.num_actions
        self.dt: float = self.backend.dt
        self.max_episode_length = round(spec.sim.episode_length_s / self.dt)
        # the noise stream: seeded as before; on the CPU the draws are the same as they have always been
        generator = torch.Generator(device=self.device).manual_seed(spec.sim.seed + 7)
        self.obs_builder = ObservationBuilder(spec.observation.policy, generator, schema=self.schema)
        self.critic_builder = (ObservationBuilder(spec.observation.critic, generator, schema=self.schema)
                               if spec.observation.critic else self.obs_builder)
        self.obs_noise = obs_noise
        self.reward = RewardComposer(spec.reward, self.dt)
        self.listeners: list[StepListener] = []
        self.episode_length = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)
        self._first_cut: Tensor | None = None  # per env, the step its current episode ends at (stagger_episodes)
        self._stagger_steps = 0  # steps until every staggered first episode has ended
        self.nan_resets = 0
        self.physics_seconds = 0.0  # wall time inside backend.step (for the time shares lapp train reports)
        self.backend.reset()
        self._obs = self.obs_builder(self.state, noise=self.obs_noise)
        self._critic_obs = self._build_critic()

    @property
    def state(self) -> dict[str, Tensor]:
        return self.backend.state

    def _build_critic(self) -> Tensor:
        if self.critic_builder is self.obs_builder:
            return self._obs
        return self.critic_builder(self.state, noise=False)

    def observations(self) -> tuple[Tensor, Tensor]:
        return self._obs, self._critic_obs

    def reset_all(self) -> tuple[Tensor, Tensor]:
        import torch

        ids = torch.arange(self.num_envs, device=self.device)
        self.backend.reset(ids)
        self.episode_length.zero_()
        self.reward.episode_sums_and_reset(ids)
        for listener in self.listeners:
            listener.on_reset(ids)
        self._obs = self.obs_builder(self.state, noise=self.obs_noise)
        self._critic_obs = self._build_critic()
        return self._obs, self._critic_obs

    def stagger_episodes(self, seed: int) -> None:
        """End each env's current episode at its own random step of the time limit, as a time-out.

        A run resumed from a checkpoint (or warm-started from another run's policy) starts every env at
        once; a policy that no longer falls would then time them all out on the same step, every episode
        length, and PPO would see every env respawn in the same iteration. An uninterrupted run has
        desynchronised them by its early falls; this spreads the first time-outs instead (legged_gym's
        random initial episode length, without changing the episode clock the task reads)."""
        import torch

        generator = torch.Generator().manual_seed(seed)
        cut = torch.randint(1, self.max_episode_length + 1, (self.num_envs,), generator=generator)
        self._first_cut = cut.to(self.device)
        self._stagger_steps = self.max_episode_length

    def step(self, actions: Tensor) -> EnvStep:
        start = time.perf_counter()
        result = self.backend.step(actions.to(self.device))
        self.physics_seconds += time.perf_counter() - start
        reward, _ = self.reward(self.state)
        time_outs = result.time_outs
        if self._first_cut is not None:
            time_outs = time_outs | ((self.episode_length + 1 >= self._first_cut) & ~result.terminated)
        dones = result.terminated | time_outs
        for listener in self.listeners:
            listener.on_step(self.state, dones)
        self.episode_length += 1
        log: dict[str, Any] = {}
        nan = result.info.get("nan_resets", 0)
        nan = nan if isinstance(nan, int) else int(nan)  # a device-filled backend: one sync, like the resets
        self.nan_resets += nan
        ids = dones.nonzero().flatten()
        if len(ids):
            for name, value in self.reward.episode_sums_and_reset(ids, per_second=True).items():
                log[f"/reward/{name}"] = value.mean()
            log["/episode/length_s"] = self.episode_length[ids].float().mean() * self.dt
            log["/episode/fall_rate"] = result.terminated[ids].float().mean()
            self.episode_length[ids] = 0
            if self._first_cut is not None:  # a staggered first episode is over: the time limit again
                self._first_cut[ids] = self.max_episode_length
            self.backend.reset(ids)
            for listener in self.listeners:
                listener.on_reset(ids)
        if self._first_cut is not None:
            self._stagger_steps -= 1
            if self._stagger_steps == 0:  # no cut is later than the time limit: the check is over
                self._first_cut = None
        if nan:
            log["/sim/nan_resets"] = float(nan)
        self._obs = self.obs_builder(self.state, noise=self.obs_noise)
        self._critic_obs = self._build_critic()
        return EnvStep(self._obs, self._critic_obs, reward, result.terminated, time_outs, log)

    def close(self) -> None:
        self.backend.close()
