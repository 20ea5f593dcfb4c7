"""Bookkeeping shared by the backends (touch-downs, the highest point), on constructed sequences."""

from __future__ import annotations

import numpy as np
import torch
from lapp_backends.common import StepHistory, start_episodes, update_feet_air, update_previous_step_entries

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
