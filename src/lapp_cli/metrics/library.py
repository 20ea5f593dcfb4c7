"""The metrics.  Batched over segments: inputs (B, T, ...) numpy arrays, output (B,) float64.

Contacts are binarised at 0.5; foot order is FL FR RL RR.  A segment of T policy steps lasts T * dt seconds.
``compute`` and ``episode_metric`` resolve parameters and check the inputs; the functions themselves are
the one definition each metric has (the scripted teacher and ``lapp eval`` both call them).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from lapp_cli.metrics.registry import METRICS
from lapp_cli.state import FEET

Segment = Mapping[str, np.ndarray]

FL, FR, RL, RR = 0, 1, 2, 3


def _contacts(seg: Segment) -> np.ndarray:
    return (np.asarray(seg["feet_contacts"]) > 0.5).astype(np.float64)


def _component(seg: Segment, name: str, index: int) -> np.ndarray:
    return np.asarray(seg[name], dtype=np.float64)[..., index]


def _select_foot(per_foot: np.ndarray, foot: str) -> np.ndarray:
    """(B, 4) -> (B,): one foot by name, or the mean over the four with foot='mean'."""
    if foot == "mean":
        return per_foot.mean(axis=-1)
    if foot not in FEET:
        raise ValueError(f"foot must be one of {', '.join(FEET)} or 'mean', not {foot!r}")
    return per_foot[..., FEET.index(foot)]


def _touchdowns(seg: Segment) -> np.ndarray:
    """(B, 4) touch-downs inside the segment, counted as the backends count ``feet_touchdown``: on contact
    filtered over two steps (in contact now or on the step before), so a one-step dropout of a loaded foot
    is no flight.  A touch-down needs two steps off the ground before it."""
    c = _contacts(seg) > 0.5
    filtered = c.copy()
    filtered[:, 1:] |= c[:, :-1]
    return (filtered[:, 1:] & ~filtered[:, :-1]).sum(axis=1).astype(np.float64)


# --- gait -----------------------------------------------------------------------------------------


@METRICS.register(requires=("feet_contacts",), unit="0–2")
def sync_error(seg: Segment, dt: float) -> np.ndarray:
    """Bounding sync error (1/T) sum_t |FL-FR| + |RL-RR| on binary contacts; 0 = perfect bound."""
    c = _contacts(seg)
    return (np.abs(c[..., FL] - c[..., FR]) + np.abs(c[..., RL] - c[..., RR])).mean(axis=1)


@METRICS.register(requires=("feet_contacts",), unit="0–2")
def trot_sync_error(seg: Segment, dt: float) -> np.ndarray:
    """Trot sync error (1/T) sum_t |FL-RR| + |FR-RL| on binary contacts; 0 = perfect trot."""
    c = _contacts(seg)
    return (np.abs(c[..., FL] - c[..., RR]) + np.abs(c[..., FR] - c[..., RL])).mean(axis=1)


@METRICS.register(requires=("feet_contacts",), unit="0–2")
def pronk_sync_error(seg: Segment, dt: float) -> np.ndarray:
    """Pronk sync error: mean over steps of how many feet must change for all four to agree (0..2)."""
    down = _contacts(seg).sum(axis=-1)
    return np.minimum(down, 4.0 - down).mean(axis=1)


@METRICS.register(requires=("feet_contacts",), unit="1/s")
def cadence(seg: Segment, dt: float) -> np.ndarray:
    """Touch-downs (on two-step filtered contact, as ``feet_touchdown``) per foot per second, averaged over
    the four feet."""
    return _touchdowns(seg).mean(axis=1) / (seg["feet_contacts"].shape[1] * dt)


@METRICS.register(requires=("feet_contacts",), unit="1/s", foot="mean")
def touchdown_rate(seg: Segment, dt: float, foot: str) -> np.ndarray:
    """Touch-downs per second of one foot (FL/FR/RL/RR); foot='mean' averages the feet (= cadence)."""
    return _select_foot(_touchdowns(seg), foot) / (seg["feet_contacts"].shape[1] * dt)


@METRICS.register(requires=("feet_contacts",), unit="fraction of steps", foot="mean")
def contact_fraction(seg: Segment, dt: float, foot: str) -> np.ndarray:
    """Share of steps a foot (FL/FR/RL/RR) is in contact; foot='mean' averages the four feet."""
    return _select_foot(_contacts(seg).mean(axis=1), foot)


@METRICS.register(requires=("feet_contacts", "feet_slip_speed"), unit="m/s", foot="mean")
def foot_slip(seg: Segment, dt: float, foot: str) -> np.ndarray:
    """Mean horizontal foot speed while in contact, m/s (0 for a foot never in contact).

    foot='mean' averages over all contact steps of all feet.  Skating with planted feet shows up here.
    """
    c = _contacts(seg)
    speed = np.asarray(seg["feet_slip_speed"], dtype=np.float64) * c
    if foot == "mean":
        num, den = speed.sum(axis=(1, 2)), c.sum(axis=(1, 2))
    else:
        num, den = _select_foot(speed.sum(axis=1), foot), _select_foot(c.sum(axis=1), foot)
    return np.divide(num, den, out=np.zeros_like(num), where=den > 0)


# --- velocity -------------------------------------------------------------------------------------


@METRICS.register(requires=("base_lin_vel", "command"), unit="m/s")
def velocity_error(seg: Segment, dt: float) -> np.ndarray:
    """Mean |v_x - command v_x|, m/s (body frame)."""
    return np.abs(_component(seg, "base_lin_vel", 0) - _component(seg, "command", 0)).mean(axis=1)


@METRICS.register(requires=("base_lin_vel", "command"), unit="fraction of steps", tolerance=0.3)
def on_command(seg: Segment, dt: float, tolerance: float) -> np.ndarray:
    """Share of steps whose |v_x - command v_x| is at most ``tolerance`` m/s: a gait criterion gated on it
    judges the gait only while the robot moves as commanded, so standing still earns no gait credit."""
    error = np.abs(_component(seg, "base_lin_vel", 0) - _component(seg, "command", 0))
    return (error <= tolerance).mean(axis=1)


@METRICS.register(requires=("base_lin_vel",), unit="m/s")
def forward_velocity(seg: Segment, dt: float) -> np.ndarray:
    """Mean forward velocity v_x, m/s (body frame)."""
    return _component(seg, "base_lin_vel", 0).mean(axis=1)


@METRICS.register(requires=("base_lin_vel",), unit="m/s")
def lateral_velocity_abs(seg: Segment, dt: float) -> np.ndarray:
    """Mean |v_y|, m/s (body frame): sideways drift."""
    return np.abs(_component(seg, "base_lin_vel", 1)).mean(axis=1)


@METRICS.register(requires=("base_ang_vel",), unit="rad/s")
def yaw_rate_abs(seg: Segment, dt: float) -> np.ndarray:
    """Mean |yaw rate|, rad/s (body frame)."""
    return np.abs(_component(seg, "base_ang_vel", 2)).mean(axis=1)


# --- posture --------------------------------------------------------------------------------------


@METRICS.register(requires=("base_height",), unit="m", target=0.34)
def height_error(seg: Segment, dt: float, target: float) -> np.ndarray:
    """Mean |base height above terrain - target|, m."""
    return np.abs(_component(seg, "base_height", 0) - target).mean(axis=1)


@METRICS.register(requires=("base_rpy",), unit="rad")
def attitude_error(seg: Segment, dt: float) -> np.ndarray:
    """Mean |roll| + |pitch|, rad."""
    return (np.abs(_component(seg, "base_rpy", 0)) + np.abs(_component(seg, "base_rpy", 1))).mean(axis=1)


@METRICS.register(requires=("projected_gravity",), unit="fraction of steps", threshold=0.8)
def upright(seg: Segment, dt: float, threshold: float) -> np.ndarray:
    """Share of steps with projected gravity z < -threshold (tilt under ~37 deg for 0.8)."""
    return (_component(seg, "projected_gravity", 2) < -threshold).mean(axis=1)


@METRICS.register(requires=("base_height",), unit="m")
def max_height(seg: Segment, dt: float) -> np.ndarray:
    """Highest base height above the terrain in the segment, m."""
    return _component(seg, "base_height", 0).max(axis=1)


@METRICS.register(requires=("base_height_max",), unit="m")
def jump_height(seg: Segment, dt: float) -> np.ndarray:
    """Highest base height above the terrain since a foot first touched the ground, m: over a whole episode
    the jump, where ``max_height`` also counts the drop from the spawn (0 if the feet never touched)."""
    return _component(seg, "base_height_max", 0).max(axis=1)


def unwrapped_pitch(projected_gravity: np.ndarray) -> np.ndarray:
    """(..., T, 3) -> (..., T) pitch in rad, continuous over full turns, for plots of a flip.

    Body-frame gravity is (sin p, ., -cos p) for pitch p, so atan2(g_x, -g_z) recovers p on the whole
    circle (Euler pitch folds back at +-90 deg); unwrapping along time then counts whole turns.  A roll
    through 90 deg flips that angle by pi, so ``backflip_rotation`` counts ``base_pitch_unwrapped`` instead.
    """
    g = np.asarray(projected_gravity, dtype=np.float64)
    return np.unwrap(np.arctan2(g[..., 0], -g[..., 2]), axis=-1)


def _largest_backward_turn(seg: Segment, low_deg: float, high_deg: float) -> np.ndarray:
    """Largest drop of ``base_pitch_unwrapped`` below its first step, counted only inside [low_deg, high_deg]
    (degrees from upright), degrees, >= 0."""
    pitch = np.clip(_component(seg, "base_pitch_unwrapped", 0), np.radians(low_deg), np.radians(high_deg))
    return np.degrees(np.maximum((pitch[:, :1] - pitch).max(axis=1), 0.0))


@METRICS.register(requires=("base_pitch_unwrapped",), unit="deg", max_deg=math.inf)
def backflip_rotation(seg: Segment, dt: float, max_deg: float) -> np.ndarray:
    """Largest backward (nose-up) rotation about the body's lateral (y) axis from the first step, degrees;
    >= 0.  Positive pitch is nose down, so backward rotation is the drop of ``base_pitch_unwrapped`` (which
    counts full turns and ignores rolls and yaws) below its start: a sideways roll scores ~0.  With
    ``max_deg`` only the turn down to that many degrees back from upright counts (360: one flip, not a tumble).
    """
    return _largest_backward_turn(seg, low_deg=-max_deg, high_deg=math.inf)


@METRICS.register(requires=("base_pitch_unwrapped",), unit="deg", turn_deg=360.0)
def flip_overturn(seg: Segment, dt: float, turn_deg: float) -> np.ndarray:
    """Largest backward rotation beyond ``turn_deg`` back from upright in the segment, degrees; >= 0: how
    far a flip tumbled on into a second turn (0 for one clean flip or less)."""
    return _largest_backward_turn(seg, low_deg=-math.inf, high_deg=-turn_deg)


@METRICS.register(requires=("base_pitch_unwrapped", "projected_gravity", "feet_contacts"), unit="fraction of steps",
                  turn_deg=360.0, margin_deg=30.0, threshold=0.8, min_feet=3)
def flip_landed(seg: Segment, dt: float, turn_deg: float, margin_deg: float, threshold: float,
                min_feet: int) -> np.ndarray:
    """Share of steps standing after a backward flip: turned at least ``turn_deg - margin_deg`` back from
    upright, upright again (projected gravity z < -threshold) and at least ``min_feet`` feet down."""
    turned = _component(seg, "base_pitch_unwrapped", 0) <= -np.radians(turn_deg - margin_deg)
    upright = _component(seg, "projected_gravity", 2) < -threshold
    standing = _contacts(seg).sum(axis=-1) >= min_feet
    return (turned & upright & standing).mean(axis=1)


# --- contacts of the body -------------------------------------------------------------------------


@METRICS.register(requires=("base_contact",), unit="fraction of steps")
def base_contact_rate(seg: Segment, dt: float) -> np.ndarray:
    """Share of steps the base or a hip touches the ground."""
    return (_component(seg, "base_contact", 0) > 0.5).mean(axis=1)


@METRICS.register(requires=("collisions",), unit="fraction of steps")
def collision_rate(seg: Segment, dt: float) -> np.ndarray:
    """Share of steps with at least one penalised body (thigh, calf) on the ground."""
    return (_component(seg, "collisions", 0) > 0.5).mean(axis=1)


# --- calling helpers ------------------------------------------------------------------------------


def compute(name: str, seg: Segment, dt: float, params: Mapping[str, Any] | None = None) -> np.ndarray:
    """Metric ``name`` on a batch (B, T, ...) of segments, with parameters checked against the registry."""
    entry = METRICS.get(name)
    resolved = entry.resolve_params(dict(params or {}))
    missing = [n for n in entry.requires if n not in seg]
    if missing:
        raise KeyError(f"metric {name!r} needs state variable(s) {', '.join(missing)}, "
                       f"which the segments do not hold (have: {', '.join(sorted(seg))})")
    return np.asarray(entry.fn(seg, dt, **resolved), dtype=np.float64)


def episode_metric(name: str, episode: Segment, dt: float, params: Mapping[str, Any] | None = None
                   ) -> float:
    """Metric ``name`` over one whole episode given as arrays (T, ...); the same function with B = 1."""
    batch = {key: np.asarray(value)[None] for key, value in episode.items()}
    return float(compute(name, batch, dt, params)[0])


def episode_metrics(name: str, episodes: Sequence[Segment], dt: float,
                    params: Mapping[str, Any] | None = None) -> np.ndarray:
    """``episode_metric`` for each of several episodes (of any lengths): (K,) float64."""
    return np.array([episode_metric(name, ep, dt, params) for ep in episodes], dtype=np.float64)
