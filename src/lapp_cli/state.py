"""The named-state contract shared by every backend and everything built on top of it.

A backend fills a dictionary ``state[name] -> tensor (num_envs, *shape)`` every policy step.  Policy
observations, env-reward terms, the LLM's state variables, predictor inputs and metrics are all built
from this dictionary by name, so a new backend that fills it reuses everything above it.

This module is data only: importing it must stay cheap (no torch, no simulator).
"""

from __future__ import annotations

from dataclasses import dataclass

FEET = ("FL", "FR", "RL", "RR")
LEGS = FEET
JOINTS = tuple(f"{leg}_{part}" for leg in LEGS for part in ("hip", "thigh", "calf"))


@dataclass(frozen=True)
class StateVar:
    """One named entry of the state dictionary."""

    name: str
    shape: tuple[int, ...]
    unit: str
    frame: str
    description: str
    labels: tuple[str, ...] = ()  # names of the components along the last axis, when meaningful

    @property
    def size(self) -> int:
        n = 1
        for d in self.shape:
            n *= d
        return n


_XYZ = ("x", "y", "z")
_RPY = ("roll", "pitch", "yaw")

STATE_VARIABLES: dict[str, StateVar] = {
    v.name: v
    for v in [
        StateVar("command", (3,), "m/s, m/s, rad/s", "body (heading)",
                 "commanded forward velocity, lateral velocity and yaw rate", ("vx", "vy", "yaw_rate")),
        StateVar("base_lin_vel", (3,), "m/s", "body", "base linear velocity in the base frame "
                 "(x forward, y left, z up)", _XYZ),
        StateVar("base_ang_vel", (3,), "rad/s", "body", "base angular velocity in the base frame "
                 "(roll rate, pitch rate, yaw rate)", _RPY),
        StateVar("base_lin_vel_world", (3,), "m/s", "world", "base linear velocity in the world frame", _XYZ),
        StateVar("base_ang_vel_world", (3,), "rad/s", "world", "base angular velocity in the world frame", _XYZ),
        StateVar("projected_gravity", (3,), "1", "body",
                 "unit gravity vector expressed in the base frame; (0, 0, -1) when upright", _XYZ),
        StateVar("base_rpy", (3,), "rad", "world", "base roll, pitch and yaw (ZYX Euler angles)", _RPY),
        StateVar("base_pos", (3,), "m", "world", "base position in the world frame", _XYZ),
        StateVar("base_height", (1,), "m", "terrain",
                 "height of the base above the terrain directly below it"),
        StateVar("base_height_max", (1,), "m", "terrain",
                 "highest base height above the terrain reached so far in this episode"),
        StateVar("ground_height", (1,), "m", "world", "terrain height directly below the base"),
        StateVar("feet_contacts", (4,), "0/1", "-", "whether each foot touches the ground (FL FR RL RR)", FEET),
        StateVar("feet_contact_forces", (4, 3), "N", "world",
                 "contact force on each foot (FL FR RL RR), x y z", _XYZ),
        StateVar("feet_heights", (4,), "m", "terrain",
                 "height of each foot's lowest point above the terrain below it (FL FR RL RR)", FEET),
        StateVar("feet_air_time", (4,), "s", "-", "time since each foot last touched the ground", FEET),
        StateVar("feet_touchdown", (4,), "0/1", "-",
                 "1 on the policy step a foot touches down after being in the air", FEET),
        StateVar("feet_last_air_time", (4,), "s", "-",
                 "length of the flight that ended with the latest touch-down of each foot", FEET),
        StateVar("feet_slip_speed", (4,), "m/s", "world",
                 "horizontal speed of each foot's contact point while in contact, 0 in the air", FEET),
        StateVar("joint_pos", (12,), "rad", "joint", "joint angles (FL FR RL RR; hip, thigh, calf)", JOINTS),
        StateVar("joint_vel", (12,), "rad/s", "joint", "joint velocities", JOINTS),
        StateVar("joint_acc", (12,), "rad/s^2", "joint",
                 "joint accelerations, finite difference over one policy step", JOINTS),
        StateVar("joint_pos_rel", (12,), "rad", "joint", "joint angles minus the default pose", JOINTS),
        StateVar("joint_limit_violation", (12,), "rad", "joint",
                 "how far each joint is outside its soft limits (0 inside)", JOINTS),
        StateVar("torques", (12,), "N m", "joint", "PD torques applied in the last physics step", JOINTS),
        StateVar("actions", (12,), "1", "joint", "the policy's action (joint-target offsets before scaling)",
                 JOINTS),
        StateVar("last_actions", (12,), "1", "joint", "the previous policy step's action", JOINTS),
        StateVar("last_base_rpy", (3,), "rad", "world", "base_rpy one policy step earlier", _RPY),
        StateVar("last_projected_gravity", (3,), "1", "body", "projected_gravity one policy step earlier", _XYZ),
        StateVar("collisions", (1,), "count", "-",
                 "number of penalised bodies (thighs, calves) touching the ground"),
        StateVar("base_contact", (1,), "0/1", "-", "whether the base or a hip touches the ground"),
        StateVar("time", (1,), "s", "-", "time since the episode started"),
    ]
}


def describe(name: str) -> StateVar:
    """Return the registry entry for ``name`` or raise ``KeyError`` with the known names."""
    try:
        return STATE_VARIABLES[name]
    except KeyError:
        known = ", ".join(sorted(STATE_VARIABLES))
        raise KeyError(f"unknown state variable {name!r}; known: {known}") from None
