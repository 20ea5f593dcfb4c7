"""The two env listeners the LAPP loop adds: segment capture and the preference reward r_p."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from torch import Tensor

    from lapp_cli.predictor.reward import PreferenceReward
    from lapp_cli.segments import SegmentBuffer


class SegmentListener:
    """Feeds every policy step into the rolling segment buffer; episode ends close windows."""

    def __init__(self, buffer: SegmentBuffer) -> None:
        self.buffer = buffer

    def on_step(self, state: dict[str, Tensor], dones: Tensor) -> None:
        self.buffer.record(state)
        if bool(dones.any()):
            self.buffer.end_episodes(dones)

    def on_reset(self, ids: Tensor) -> None:
        """Nothing to do: ``end_episodes`` already restarted those envs' windows."""


class PreferenceListener:
    """r_p of each step from the current predictor, one token per env and step (cached history).

    Swapping in a refit predictor starts fresh histories: for the next seq_len - 1 steps the windows are
    padded as at an episode start. Before the first predictor exists r_p is 0.
    """

    def __init__(self, num_envs: int, beta: float) -> None:
        self.num_envs = num_envs
        self.beta = beta
        self.model: PreferenceReward | None = None
        self._stream = None
        self._last = torch.zeros(num_envs)
        self.seconds = 0.0  # wall time spent computing r_p

    def set_model(self, model: PreferenceReward) -> None:
        self.model = model
        self._stream = model.stream(self.num_envs)

    def on_step(self, state: dict[str, Tensor], dones: Tensor) -> None:
        if self.model is None or self._stream is None:
            return
        start = time.perf_counter()
        self._last = self._stream.step(self.model.features(state)).to("cpu")
        self.seconds += time.perf_counter() - start

    def on_reset(self, ids: Tensor) -> None:
        if self._stream is not None:
            self._stream.reset(ids)

    def last_reward(self) -> Tensor:
        return self._last
