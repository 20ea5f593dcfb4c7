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
    """Feeds every policy step into the rolling segment buffer; episode ends close windows.  The buffer keeps
    its records on the state's device: no host copy per step (``end_iteration`` copies once per iteration)."""

    def __init__(self, buffer: SegmentBuffer) -> None:
        self.buffer = buffer

    def on_step(self, state: dict[str, Tensor], dones: Tensor) -> None:
        self.buffer.record(state)
        self.buffer.end_episodes(dones)  # a mask: no env done is a no-op, without asking the device

    def on_reset(self, ids: Tensor) -> None:
        """Nothing to do: ``end_episodes`` already restarted those envs' windows."""


class PreferenceListener:
    """r_p of each step from the current predictor, one token per env and step (cached history).

    The last seq_len - 1 raw feature rows of every env are kept, so a refit predictor swapped in mid-episode
    starts from the real history (``RewardStream.prime``) rather than from padding. Before the first
    predictor exists r_p is 0.

    Everything per step stays on the devices involved: the features and their history on the state's
    device, r_p moved (once, if the predictor lives elsewhere) to the state's device, where the env reward
    it is added to lives.  ``device`` fixes that device up front; None takes it from the first step.
    """

    def __init__(self, num_envs: int, beta: float, device: str | torch.device | None = None) -> None:
        self.num_envs = num_envs
        self.beta = beta
        self.model: PreferenceReward | None = None
        self._stream = None
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self._device_fixed = device is not None
        self._last = torch.zeros(num_envs, device=self.device)
        self._history: Tensor | None = None  # (num_envs, seq_len - 1, dim), oldest first
        self._valid = torch.zeros(num_envs, dtype=torch.long, device=self.device)  # real steps in the history
        self.seconds = 0.0  # wall time spent computing r_p

    def _follow(self, device: torch.device) -> None:
        """Take the state's device at the first step (when none was given)."""
        self._device_fixed = True
        if device != self.device:
            self.device = device
            self._last = self._last.to(device)
            self._valid = self._valid.to(device)
            if self._history is not None:
                self._history = self._history.to(device)

    def set_model(self, model: PreferenceReward) -> None:
        stream = model.stream(self.num_envs)
        keep = model.seq_len - 1
        if keep > 0 and self._history is not None and self._history.shape[2] == model.input_dim:
            stream.prime(self._history[:, -keep:].to(model.device), self._valid.clamp(max=keep).to(model.device))
        self.model, self._stream = model, stream

    def on_step(self, state: dict[str, Tensor], dones: Tensor) -> None:
        if not self._device_fixed:
            self._follow(dones.device)
        if self.model is None or self._stream is None:
            return
        start = time.perf_counter()
        features = self.model.features(state)
        if not isinstance(features, torch.Tensor):
            features = torch.as_tensor(features, device=self.device)
        self._last = self._stream.step(features).to(self.device)
        keep = self.model.seq_len - 1
        if keep > 0:
            row = features.detach().to(self.device, torch.float32).unsqueeze(1)
            self._history = row if self._history is None else torch.cat([self._history, row], 1)[:, -keep:]
            self._valid = (self._valid + 1).clamp(max=keep)
        self.seconds += time.perf_counter() - start

    def on_reset(self, ids: Tensor) -> None:
        self._valid[ids.to(self._valid.device)] = 0
        if self._stream is not None:
            self._stream.reset(ids.to(self.model.device) if self.model is not None else ids)

    def last_reward(self) -> Tensor:
        return self._last
