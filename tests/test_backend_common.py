"""Touch-down bookkeeping shared by the backends, on constructed contact sequences."""

from __future__ import annotations

import numpy as np
import torch
from lapp_backends.common import update_feet_air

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
