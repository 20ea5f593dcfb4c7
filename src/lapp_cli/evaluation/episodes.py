"""Roll a loaded policy out for one episode per env and keep each episode's named state.

The recorder is an env listener, so it sees each step's state before finished envs are reset: the last
step of an episode (the fall itself) is recorded as it happened.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from lapp_cli.evaluation.metrics import Episodes

if TYPE_CHECKING:
    from torch import Tensor

    from lapp_cli.evaluation.policy import LoadedPolicy
    from lapp_cli.state import StateVar


class EpisodeRecorder:
    """Listener: the first episode of each of ``num_envs`` envs, ``names`` only, at most ``max_steps`` steps."""

    def __init__(self, names: Sequence[str], num_envs: int, max_steps: int,
                 schema: Mapping[str, StateVar]) -> None:
        self.buffers = {n: np.zeros((num_envs, max_steps, *schema[n].shape), dtype=np.float32) for n in names}
        self.length = np.zeros(num_envs, dtype=np.int64)
        self.active = np.ones(num_envs, dtype=bool)
        self.max_steps = max_steps

    def on_step(self, state: Mapping[str, Tensor], dones: Tensor) -> None:
        rows = np.flatnonzero(self.active & (self.length < self.max_steps))
        if not len(rows):
            return
        t = self.length[rows]
        for name, buf in self.buffers.items():
            buf[rows, t] = np.asarray(state[name])[rows]
        self.length[rows] += 1
        done = np.asarray(dones, dtype=bool)[rows] | (self.length[rows] >= self.max_steps)
        self.active[rows[done]] = False

    def on_reset(self, ids: Tensor) -> None:  # later episodes are not recorded
        pass

    def episodes(self) -> list[dict[str, np.ndarray]]:
        return [{n: buf[i, :self.length[i]].copy() for n, buf in self.buffers.items()}
                for i in range(len(self.length))]


def run_episodes(loaded: LoadedPolicy, names: Sequence[str], max_steps: int | None = None) -> Episodes:
    """One episode per env with the deterministic policy; ``max_steps`` cuts episodes short (plots)."""
    import torch

    env = loaded.env
    limit = env.max_episode_length if max_steps is None else min(max_steps, env.max_episode_length)
    recorder = EpisodeRecorder(names, env.num_envs, limit, env.schema)
    env.listeners.append(recorder)
    terminated = np.zeros(env.num_envs, dtype=bool)
    try:
        obs = loaded.vecenv.get_observations()
        with torch.inference_mode():
            while recorder.active.any():
                was_active = recorder.active.copy()
                obs, _, dones, extras = loaded.vecenv.step(loaded.policy(obs))
                fell = (dones & ~extras["time_outs"]).cpu().numpy()
                terminated |= was_active & fell
    finally:
        env.listeners.remove(recorder)
    return Episodes(recorder.episodes(), terminated, env.dt)
