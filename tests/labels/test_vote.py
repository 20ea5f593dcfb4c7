"""Majority vote over samples and the label mapping."""

from __future__ import annotations

import numpy as np
import pytest

from lapp_cli.labels import majority, to_y
from lapp_cli.labels.vote import count_votes

pytestmark = pytest.mark.unit


# --- votes --------------------------------------------------------------------------------------------


def test_majority_vote_and_label_mapping() -> None:
    samples = np.array([[0, 1, 2, 3, 1], [0, 1, 2, 3, 0], [1, 1, 2, 3, 1]])
    votes = count_votes(samples)
    assert votes.tolist()[0] == [2, 1, 0, 0] and votes.sum(axis=1).tolist() == [3] * 5
    winner, ties = majority(votes, np.random.default_rng(0))
    assert winner.tolist() == [0, 1, 2, 3, 1] and not ties.any()
    y = to_y(winner)
    assert y[:3].tolist() == [0.0, 1.0, 0.5] and np.isnan(y[3])
    none, _ = majority(np.zeros((1, 4)), np.random.default_rng(0))
    assert none.tolist() == [-1] and np.isnan(to_y(none)).all()


def test_ties_are_broken_at_random_and_reproducibly() -> None:
    votes = np.tile([[7, 7, 1, 0]], (4000, 1))
    winner, ties = majority(votes, np.random.default_rng(5))
    assert ties.all() and set(winner.tolist()) == {0, 1}
    assert abs((winner == 1).mean() - 0.5) < 0.04
    again, _ = majority(votes, np.random.default_rng(5))
    np.testing.assert_array_equal(winner, again)
