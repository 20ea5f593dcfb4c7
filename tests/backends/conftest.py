"""What the backend tests share: an open-loop gait the same on every simulator."""

from __future__ import annotations

import math

import numpy as np
import torch


def trot_action(k: int, dt: float) -> torch.Tensor:
    """An open-loop trot: diagonal pairs half a cycle apart (thigh sweeps back in stance, calf folds in swing)."""
    action = np.zeros(12)
    freq, thigh, calf = 1.5, 0.4, 1.0  # Hz, rad, rad
    for leg, phase in ((0, 0.0), (3, 0.0), (1, math.pi), (2, math.pi)):  # FL+RR, then FR+RL
        phi = 2 * math.pi * freq * k * dt + phase
        action[3 * leg + 1] = thigh * math.sin(phi)
        action[3 * leg + 2] = -calf * max(0.0, -math.cos(phi))
    return torch.tensor(action / 0.25, dtype=torch.float32)[None]
