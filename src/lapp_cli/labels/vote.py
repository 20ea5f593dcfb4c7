"""Majority vote over samples, and the label mapping 0 -> y=0, 1 -> y=1, 2 -> y=0.5, 3 -> dropped."""

from __future__ import annotations

import numpy as np

# y for each label value: 0 = first segment preferred, 1 = second, 2 = equal, 3 = incomparable (dropped)
LABEL_TO_Y = np.array([0.0, 1.0, 0.5, np.nan], dtype=np.float32)


def count_votes(samples: np.ndarray) -> np.ndarray:
    """(S, P) labels in 0..3 -> (P, 4) how many samples gave each label."""
    samples = np.asarray(samples, dtype=np.int64)
    return np.stack([(samples == k).sum(axis=0) for k in range(4)], axis=-1).astype(np.int32)


def majority(votes: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Winning label per pair (-1 where there are no votes) and a tie mask; ties are broken at random."""
    votes = np.asarray(votes)
    top = votes.max(axis=1, keepdims=True)
    leaders = (votes == top) & (top > 0)
    ties = leaders.sum(axis=1) > 1
    # a random key per candidate, highest among the leaders wins: uniform over tied labels
    keys = np.where(leaders, rng.random(votes.shape), -1.0)
    winner = np.where(top[:, 0] > 0, keys.argmax(axis=1), -1)
    return winner.astype(np.int64), ties


def to_y(winner: np.ndarray) -> np.ndarray:
    """Winning labels (-1 = none) -> y in {0, 0.5, 1}, NaN for incomparable or missing."""
    winner = np.asarray(winner)
    y = np.full(winner.shape, np.nan, dtype=np.float32)
    ok = winner >= 0
    y[ok] = LABEL_TO_Y[winner[ok]]
    return y
