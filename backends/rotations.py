"""Vectorised quaternion helpers (MuJoCo order w x y z, body -> world).

The readout helpers (``rotate`` ... ``flip_rpy``) take numpy arrays or torch tensors alike and answer in
kind, so one definition serves the CPU simulators' host arrays and the warp backend's device tensors; the
spawn helpers below them are numpy.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from array_api_compat import numpy as np_namespace


def namespace(x: Any) -> Any:
    """The array-API namespace of ``x``: numpy's for numpy arrays, torch's for tensors (without importing
    torch for the numpy ones)."""
    if isinstance(x, np.ndarray):
        return np_namespace
    from array_api_compat import torch as torch_namespace

    return torch_namespace


def _cross(a: Any, b: Any) -> Any:
    # np.cross costs several axis moves per call; this is the same product, row by row
    ax, ay, az = a[:, 0], a[:, 1], a[:, 2]
    bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
    return namespace(a).stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=1)


def rotate(q: Any, v: Any) -> Any:
    """q (n, 4) applied to v (n, 3): body-frame vectors in the world frame."""
    w, u = q[:, :1], q[:, 1:]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def rotate_inverse(q: Any, v: Any) -> Any:
    """World-frame vectors v (n, 3) in the body frame of q (n, 4)."""
    w, u = q[:, :1], q[:, 1:]
    t = 2.0 * _cross(u, v)
    return v - w * t + _cross(u, t)


def gravity_in_body(q: Any) -> Any:
    """The world's (0, 0, -1) in the body frame of q (n, 4): the third row of R, negated."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return namespace(q).stack([2.0 * (w * y - x * z), -2.0 * (y * z + w * x), 2.0 * (x * x + y * y) - 1.0], axis=1)


def rpy(q: Any) -> Any:
    """Roll, pitch, yaw (ZYX Euler angles) of q (n, 4), (n, 3)."""
    xp = namespace(q)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = xp.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = xp.asin(xp.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = xp.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return xp.stack([roll, pitch, yaw], axis=1)


def flip_rpy(q: Any) -> Any:
    """Roll, pitch, yaw (n, 3) of q (n, 4) as intrinsic z-x-y Euler angles: yaw, then roll, then pitch about
    the body y axis last.  Roll is the tilt of the body's lateral (y) axis out of the horizontal, yaw that
    axis' heading and pitch the turn about it on the whole circle (-pi, pi]; a flip about the body y axis
    moves the pitch alone, where the ZYX angles of ``rpy`` fold the pitch at 90 degrees and jump roll and
    yaw by pi.  Singular only with the lateral axis vertical (roll +-90 degrees)."""
    xp = namespace(q)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = xp.asin(xp.clip(2.0 * (y * z + w * x), -1.0, 1.0))  # world z of the body y axis
    pitch = xp.atan2(2.0 * (w * y - x * z), 1.0 - 2.0 * (x * x + y * y))  # -(world z of x), world z of z
    yaw = xp.atan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (x * x + z * z))  # -(world x of y), world y of y
    return xp.stack([roll, pitch, yaw], axis=1)


def from_pitch(pitch: np.ndarray) -> np.ndarray:
    """Quaternions (n, 4) of rotations by ``pitch`` about the y axis."""
    half = 0.5 * pitch
    zeros = np.zeros_like(half)
    return np.stack([np.cos(half), zeros, np.sin(half), zeros], axis=1)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of quaternions (..., 4): the rotation b, then a."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def euler_quat(euler: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) of intrinsic x-y-z Euler angles (..., 3), as MJCF's ``euler`` reads them."""
    half = np.asarray(euler, dtype=np.float64) / 2.0
    c, s, o = np.cos(half), np.sin(half), np.zeros(half.shape[:-1])
    qx = np.stack([c[..., 0], s[..., 0], o, o], axis=-1)
    qy = np.stack([c[..., 1], o, s[..., 1], o], axis=-1)
    qz = np.stack([c[..., 2], o, o, s[..., 2]], axis=-1)
    return quat_mul(quat_mul(qx, qy), qz)


def yaw_then_tilt(euler: np.ndarray) -> np.ndarray:
    """Quaternions (n, 4) of a tilt about x then y, then a yaw about the world z (``euler`` (n, 3) x y z):
    how a task's object is placed, so a drawn yaw turns it as it stands."""
    yaw, tilt = np.zeros_like(euler), euler.copy()
    yaw[:, 2], tilt[:, 2] = euler[:, 2], 0.0
    return quat_mul(euler_quat(yaw), euler_quat(tilt))
