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

    The last seq_len - 1 raw feature rows of every env are kept, so a refit predictor swapped in mid-episode
    starts from the real history (``RewardStream.prime``) rather than from padding. Before the first
    predictor exists r_p is 0.
    """

    def __init__(self, num_envs: int, beta: float) -> None:
        self.num_envs = num_envs
        self.beta = beta
        self.model: PreferenceReward | None = None
        self._stream = None
        self._last = torch.zeros(num_envs)
        self._history: Tensor | None = None  # (num_envs, seq_len - 1, dim), oldest first
        self._valid = torch.zeros(num_envs, dtype=torch.long)  # real steps of this episode in the history
        self.seconds = 0.0  # wall time spent computing r_p

    def set_model(self, model: PreferenceReward) -> None:
        stream = model.stream(self.num_envs)
        keep = model.seq_len - 1
        if keep > 0 and self._history is not None and self._history.shape[2] == model.input_dim:
            stream.prime(self._history[:, -keep:], self._valid.clamp(max=keep))
        self.model, self._stream = model, stream

    def on_step(self, state: dict[str, Tensor], dones: Tensor) -> None:
        if self.model is None or self._stream is None:
            return
        start = time.perf_counter()
        features = torch.as_tensor(self.model.features(state))
        self._last = self._stream.step(features).to("cpu")
        keep = self.model.seq_len - 1
        if keep > 0:
            row = features.detach().to("cpu", torch.float32).unsqueeze(1)
            self._history = row if self._history is None else torch.cat([self._history, row], 1)[:, -keep:]
            self._valid = (self._valid + 1).clamp(max=keep)
        self.seconds += time.perf_counter() - start

    def on_reset(self, ids: Tensor) -> None:
        self._valid[ids] = 0
        if self._stream is not None:
            self._stream.reset(ids)

    def last_reward(self) -> Tensor:
        return self._last
