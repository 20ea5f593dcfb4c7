"""Bookkeeping shared by the backends (touch-downs, the highest point, the unwrapped pitch), on constructed
sequences."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from lapp_backends.common import StepHistory, start_episodes, update_feet_air, update_previous_step_entries

pytestmark = pytest.mark.unit


DT = 0.02


def run(sequence: list[int]) -> tuple[list[bool], list[float]]:
    names = ("feet_contacts", "feet_air_time", "feet_touchdown", "feet_last_air_time")
    state = {name: torch.zeros(1, 4) for name in names}
    last = torch.zeros(1, 4, dtype=torch.bool)
    touchdowns, flights = [], []
    for c in sequence:
        state["feet_contacts"][0, 0] = c
        update_feet_air(state, last, DT)
        touchdowns.append(bool(state["feet_touchdown"][0, 0]))
        flights.append(float(state["feet_last_air_time"][0, 0]))
    return touchdowns, flights


def test_a_flight_ends_in_one_touchdown_with_its_length() -> None:
    touchdowns, flights = run([1, 1, 0, 0, 0, 0, 0, 1, 1])
    assert touchdowns == [False] * 7 + [True, False]
    assert np.isclose(flights[7], 5 * DT)  # five steps without contact


def test_a_one_step_contact_dropout_is_not_a_flight() -> None:
    touchdowns, _ = run([1, 1, 0, 1, 1, 0, 1, 1])
    assert not any(touchdowns)


def highest_points(heights: list[float], contacts: list[int], reset_at: int = -1) -> list[float]:
    """base_height_max after each step of a base height / any-foot-contact sequence (one env)."""
    state = {"base_height": torch.tensor([[heights[0]]]), "base_height_max": torch.zeros(1, 1),
             "feet_contacts": torch.zeros(1, 4)}
    history = StepHistory.zeros(1, 12, 4)
    start_episodes(state, torch.arange(1), history)
    peaks = []
    for k, (h, c) in enumerate(zip(heights, contacts, strict=True)):
        state["base_height"][0, 0], state["feet_contacts"][0, :] = h, c
        if k == reset_at:  # a new episode begins at this step's state
            start_episodes(state, torch.arange(1), history)
        else:
            update_previous_step_entries(state, history, DT)
        peaks.append(round(float(state["base_height_max"][0, 0]), 6))
    return peaks


def test_the_drop_from_the_spawn_is_not_a_jump_but_a_jump_after_landing_is() -> None:
    heights = [0.42, 0.38, 0.33, 0.30, 0.31, 0.40, 0.50, 0.45, 0.31, 0.30]
    contacts = [0, 0, 0, 1, 1, 0, 0, 0, 1, 1]
    assert highest_points(heights, contacts) == [0.0, 0.0, 0.0, 0.30, 0.31, 0.40, 0.50, 0.50, 0.50, 0.50]


def test_a_new_episode_waits_for_its_own_landing() -> None:
    heights = [0.30, 0.50, 0.30, 0.80, 0.60, 0.30, 0.35]
    contacts = [1, 0, 1, 0, 0, 1, 1]
    assert highest_points(heights, contacts, reset_at=3) == [0.30, 0.50, 0.50, 0.0, 0.0, 0.30, 0.35]


def test_the_unwrapped_pitch_counts_on_through_a_full_backward_flip() -> None:
    """base_pitch_unwrapped falls by 2 pi over one backward turn, where the Euler pitch folds at 90 deg."""
    n, steps, rate = 2, 40, -2 * math.pi / 40  # one full backward turn in 40 steps
    state = {"projected_gravity": torch.zeros(n, 3), "last_projected_gravity": torch.zeros(n, 3),
             "base_ang_vel": torch.zeros(n, 3), "base_pitch_unwrapped": torch.zeros(n, 1),
             "actions": torch.zeros(n, 12)}

    def gravity(pitch: float) -> torch.Tensor:  # body-frame gravity of a pure pitch: (sin p, 0, -cos p)
        return torch.tensor([math.sin(pitch), 0.0, -math.cos(pitch)]).repeat(n, 1)

    state["projected_gravity"][:] = gravity(0.1)
    history = StepHistory.zeros(n, 12, 4)
    start_episodes(state, torch.arange(n), history)
    for k in range(1, steps + 1):
        state["last_projected_gravity"].copy_(state["projected_gravity"])  # as begin_step keeps it
        state["projected_gravity"][:] = gravity(0.1 + rate * k)
        update_previous_step_entries(state, history, 0.02)
    torch.testing.assert_close(state["base_pitch_unwrapped"][:, 0], torch.full((n,), 0.1 - 2 * math.pi))
