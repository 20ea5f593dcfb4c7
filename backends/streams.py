"""Per-env random streams: each env draws from its own counter-based stream (SplitMix64 hashing).

Draws for one env depend only on the seed, the env index and how many draws that env has made, so
resetting or pushing some envs never changes what the others see, and runs replay bit for bit.
"""

from __future__ import annotations

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_ENV = np.uint64(0xD1B54A32D192ED03)


def _splitmix(x: np.ndarray) -> np.ndarray:
    x = x + _GOLDEN
    x = (x ^ (x >> np.uint64(30))) * _MIX1
    x = (x ^ (x >> np.uint64(27))) * _MIX2
    return x ^ (x >> np.uint64(31))


class EnvStreams:
    def __init__(self, num_envs: int, seed: int) -> None:
        envs = np.arange(num_envs, dtype=np.uint64)
        self._key = _splitmix(_splitmix(np.full(num_envs, seed, dtype=np.uint64)) ^ (envs * _ENV))
        self._draws = np.zeros(num_envs, dtype=np.uint64)

    def uniform(self, ids: np.ndarray, low: float | np.ndarray, high: float | np.ndarray, n: int
                ) -> np.ndarray:
        """(len(ids), n) floats in [low, high); one draw of n numbers from each env's stream."""
        draw = self._draws[ids]
        self._draws[ids] = draw + np.uint64(1)
        x = _splitmix(_splitmix(self._key[ids] + draw * _GOLDEN)[:, None] + np.arange(n, dtype=np.uint64))
        unit = (x >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)  # 53 bits
        return low + (np.asarray(high) - low) * unit
