"""Bookkeeping shared by every backend, so the named state means the same thing on each simulator."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from lapp_cli.spec.models import TerminationSpec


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


def update_previous_step_entries(state: dict[str, np.ndarray], last_joint_vel: np.ndarray,
                                 last_contact: np.ndarray, dt: float) -> None:
    """joint_acc, touch-downs / air times and base_height_max: the entries that need the previous step."""
    np.subtract(state["joint_vel"], last_joint_vel, out=state["joint_acc"])
    state["joint_acc"] /= dt
    update_feet_air(state, last_contact, dt)
    np.maximum(state["base_height_max"], state["base_height"], out=state["base_height_max"])


def terminated(termination: TerminationSpec, state: dict[str, np.ndarray]) -> np.ndarray:
    """Bool (num_envs,): the task's termination conditions on the named state."""
    out = np.zeros(state["base_contact"].shape[0], dtype=bool)
    if termination.base_contact:
        out |= state["base_contact"][:, 0] > 0
    if termination.max_roll is not None:
        out |= np.abs(state["base_rpy"][:, 0]) > termination.max_roll
    if termination.max_pitch is not None:
        out |= np.abs(state["base_rpy"][:, 1]) > termination.max_pitch
    if termination.min_base_height is not None:
        out |= state["base_height"][:, 0] < termination.min_base_height
    return out
