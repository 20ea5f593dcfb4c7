"""What the labelling tests share: pairs whose true preference is known exactly."""

from __future__ import annotations

import numpy as np

from lapp_cli.pairs import PairSet

T, DT = 24, 0.02  # steps per segment, seconds per step


def tracking_pairs(n: int, seed: int = 0) -> tuple[PairSet, np.ndarray]:
    """Pairs differing only in tracking error, and the exact score difference s1 - s0 (weight -1)."""
    rng = np.random.default_rng(seed)
    err = rng.uniform(0, 1, (n, 2))
    segs = {"command": np.zeros((n, 2, T, 3), dtype=np.float32), "base_lin_vel": np.zeros((n, 2, T, 3))}
    segs["base_lin_vel"][..., 0] = err[..., None]
    return PairSet.new(segs, meta={"dt": DT}), -(err[:, 1] - err[:, 0])
