"""Bookkeeping shared by every backend, so the named state means the same thing on each simulator."""

from __future__ import annotations

import numpy as np


def update_feet_air(state: dict[str, np.ndarray], last_contact: np.ndarray, dt: float) -> None:
    """Touch-downs and air times from this policy step's foot contacts (in place; updates ``last_contact``).

    Contact is filtered over two steps (in contact now or on the previous step), so a one-step dropout of a
    loaded foot's contact is not a flight: without it, contact flicker counts as many very short flights,
    which the air-time reward punishes as if the robot were tapping its feet.
    """
    contact = state["feet_contacts"] > 0
    filtered = contact | last_contact
    air = state["feet_air_time"]
    touchdown = filtered & (air > 0)  # in the air at the end of the previous step, touching now
    air += dt
    state["feet_touchdown"][:] = touchdown
    np.copyto(state["feet_last_air_time"], air, where=touchdown)
    air[filtered] = 0.0
    last_contact[:] = contact
