"""Synthetic labelled pairs with a hidden reward, for tests and benchmarks of the predictor.

Segments hold the default predictor variables (command, base velocities, height, attitude, contacts) as
plausible random processes.  Two hidden preferences:

- ``markovian``: per-step reward = forward velocity − 4·|base height − 0.3 m| (a state-only reward);
- ``touchdowns``: per-step reward = number of feet touching down (0 → 1) at that step.  Contacts follow a
  trot with a random period per segment that divides T, at 50 % duty, so every segment has the same
  multiset of contact states: a Markovian model sees no difference, only history tells the cadence.

Labels: 1 when the second segment's hidden return is higher, 0 when lower, 0.5 on a tie.
"""

from __future__ import annotations

import numpy as np

from lapp_cli.pairs import PairSet

TROT = np.array([0.0, 0.5, 0.5, 0.0])  # phase offsets FL FR RL RR (fraction of a period)


def _smooth(rng: np.random.Generator, shape: tuple[int, ...], scale: float) -> np.ndarray:
    """AR(1) noise along axis -2 (time) with per-step std ``scale``."""
    out = np.empty(shape)
    out[..., 0, :] = rng.normal(0, scale, shape[:-2] + shape[-1:])
    for t in range(1, shape[-2]):
        out[..., t, :] = 0.8 * out[..., t - 1, :] + rng.normal(0, scale, shape[:-2] + shape[-1:])
    return out


def segments(n: int, steps: int, kind: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """``n`` segments of ``steps`` steps: name -> (n, steps, *shape) float32."""
    vx_mean = rng.uniform(-0.5, 2.0, (n, 1, 1))
    height_mean = rng.uniform(0.1, 0.45, (n, 1, 1))
    lin = _smooth(rng, (n, steps, 3), 0.15) + np.concatenate([vx_mean, np.zeros((n, 1, 2))], -1)
    height = height_mean + _smooth(rng, (n, steps, 1), 0.02)
    command = np.zeros((n, steps, 3))
    command[..., 0] = rng.uniform(0.0, 2.2, (n, 1))
    if kind == "touchdowns":
        periods = np.array([p for p in range(2, steps + 1) if steps % p == 0 and p % 2 == 0])
        period = rng.choice(periods, (n, 1, 1))
        phase = (np.arange(steps)[None, :, None] / period + TROT[None, None, :]
                 + rng.integers(0, steps, (n, 1, 1)) / period) % 1.0
        contacts = (phase < 0.5).astype(np.float64)
    else:
        contacts = (rng.random((n, steps, 4)) < 0.6).astype(np.float64)
    arrays = {"command": command, "base_lin_vel": lin, "base_ang_vel": _smooth(rng, (n, steps, 3), 0.2),
              "base_height": height, "base_rpy": _smooth(rng, (n, steps, 3), 0.05), "feet_contacts": contacts}
    return {k: v.astype(np.float32) for k, v in arrays.items()}


def hidden_rewards(seg: dict[str, np.ndarray], kind: str) -> np.ndarray:
    """Per-step hidden reward (..., T)."""
    if kind == "markovian":
        return seg["base_lin_vel"][..., 0] - 4.0 * np.abs(seg["base_height"][..., 0] - 0.3)
    if kind == "touchdowns":
        c = seg["feet_contacts"]
        down = np.zeros(c.shape[:-1])
        down[..., 1:] = ((c[..., 1:, :] > 0.5) & (c[..., :-1, :] < 0.5)).sum(-1)
        return down
    raise ValueError(f"unknown hidden preference {kind!r}")


def labelled_pairs(n_pairs: int, steps: int = 24, kind: str = "markovian", seed: int = 0) -> PairSet:
    """A labelled ``PairSet`` whose labels come from the hidden reward's segment returns."""
    rng = np.random.default_rng(seed)
    seg = segments(2 * n_pairs, steps, kind, rng)
    paired = {k: v.reshape(n_pairs, 2, *v.shape[1:]) for k, v in seg.items()}
    ret = hidden_rewards(paired, kind).sum(-1)
    pairs = PairSet.new(paired, meta={"task": f"synthetic-{kind}", "dt": 0.02})
    pairs.label[:] = np.where(ret[:, 1] > ret[:, 0], 1.0, np.where(ret[:, 1] < ret[:, 0], 0.0, 0.5))
    return pairs
