"""Metrics of the bimanual manipulation tasks: batched over segments (B, T, ...) -> (B,), as the library's.

The scripted teacher's criteria and the task files' success rules (``[eval.success]``, over an episode's
last steps) both read these.  ``reduce`` picks the mean over the steps, the last step or the smallest value.
"""

from __future__ import annotations

import math

import numpy as np

from lapp_cli.metrics.library import Segment
from lapp_cli.metrics.registry import METRICS

REDUCE = ("mean", "last", "min")


def _reduce(values: np.ndarray, reduce: str) -> np.ndarray:
    """(B, T) -> (B,)."""
    if reduce == "mean":
        return values.mean(axis=1)
    if reduce == "last":
        return values[:, -1]
    if reduce == "min":
        return values.min(axis=1)
    raise ValueError(f"reduce must be one of {', '.join(REDUCE)}, not {reduce!r}")


def _scalar(seg: Segment, name: str) -> np.ndarray:
    return np.asarray(seg[name], dtype=np.float64)[..., 0]


def rotation_to_yaw(quat: np.ndarray, goal_yaw: float) -> np.ndarray:
    """Angle (rad, 0..pi) of the rotation from orientations ``quat`` (..., 4) to a yaw of ``goal_yaw``."""
    goal = np.array([math.cos(goal_yaw / 2.0), 0.0, 0.0, math.sin(goal_yaw / 2.0)])
    dot = np.abs((np.asarray(quat, dtype=np.float64) * goal).sum(axis=-1))
    return 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))


@METRICS.register(requires=("object_goal_distance",), unit="m", reduce="mean")
def object_goal_distance(seg: Segment, dt: float, reduce: str) -> np.ndarray:
    """Distance from the object to its goal, m (mean, last or min over the steps)."""
    return _reduce(_scalar(seg, "object_goal_distance"), reduce)


@METRICS.register(requires=("object_goal_distance",), unit="fraction of steps", threshold=0.05)
def object_at_goal(seg: Segment, dt: float, threshold: float) -> np.ndarray:
    """Fraction of the steps with the object within ``threshold`` m of its goal."""
    return (_scalar(seg, "object_goal_distance") < threshold).mean(axis=1)


@METRICS.register(requires=("right_tips_to_object", "left_tips_to_object"), unit="fraction of steps", threshold=0.03)
def fingertips_near_object(seg: Segment, dt: float, threshold: float) -> np.ndarray:
    """Fraction of the steps on which a fingertip of either hand is within ``threshold`` m of the object."""
    tips = np.concatenate([np.asarray(seg["right_tips_to_object"]), np.asarray(seg["left_tips_to_object"])], axis=-1)
    return (tips < threshold).any(axis=-1).mean(axis=1)


@METRICS.register(requires=("object_quat",), unit="rad", goal_yaw=-1.5708, reduce="mean")
def cup_rotation_error(seg: Segment, dt: float, goal_yaw: float, reduce: str) -> np.ndarray:
    """Angle between the object's orientation and the goal yaw, rad (mean, last or min over the steps)."""
    return _reduce(rotation_to_yaw(seg["object_quat"], goal_yaw), reduce)


@METRICS.register(requires=("object_quat",), unit="fraction of steps", goal_yaw=-1.5708, tolerance=0.35)
def cup_at_goal(seg: Segment, dt: float, goal_yaw: float, tolerance: float) -> np.ndarray:
    """Fraction of the steps with the object turned to within ``tolerance`` rad of the goal yaw."""
    return (rotation_to_yaw(seg["object_quat"], goal_yaw) < tolerance).mean(axis=1)


@METRICS.register(requires=("left_palm_to_left_handle", "right_palm_to_right_handle"), unit="m")
def handle_distance(seg: Segment, dt: float) -> np.ndarray:
    """Mean over the steps of each palm's distance to its handle, averaged over the two hands, m."""
    both = _scalar(seg, "left_palm_to_left_handle") + _scalar(seg, "right_palm_to_right_handle")
    return (0.5 * both).mean(axis=1)


@METRICS.register(requires=("object_lin_vel",), unit="m/s")
def object_speed(seg: Segment, dt: float) -> np.ndarray:
    """Mean speed of the object over the steps, m/s."""
    return np.linalg.norm(np.asarray(seg["object_lin_vel"], dtype=np.float64), axis=-1).mean(axis=1)


@METRICS.register(requires=("spout_to_container",), unit="m", reduce="mean")
def spout_container_distance(seg: Segment, dt: float, reduce: str) -> np.ndarray:
    """Distance from the kettle's spout to the container's rim, m (mean, last or min over the steps)."""
    return _reduce(_scalar(seg, "spout_to_container"), reduce)


@METRICS.register(requires=("spout_to_container",), unit="fraction of steps", threshold=0.1)
def spout_over_container(seg: Segment, dt: float, threshold: float) -> np.ndarray:
    """Fraction of the steps with the spout within ``threshold`` m of the container's rim."""
    return (_scalar(seg, "spout_to_container") < threshold).mean(axis=1)


@METRICS.register(requires=("left_forefinger_to_handle",), unit="m")
def forefinger_to_handle(seg: Segment, dt: float) -> np.ndarray:
    """Mean distance from the left forefinger to the kettle's handle, m."""
    return _scalar(seg, "left_forefinger_to_handle").mean(axis=1)


@METRICS.register(requires=("right_forefinger_to_container",), unit="m")
def forefinger_to_container(seg: Segment, dt: float) -> np.ndarray:
    """Mean distance from the right forefinger to the container's rim, m."""
    return _scalar(seg, "right_forefinger_to_container").mean(axis=1)
