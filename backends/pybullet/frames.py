"""PyBullet's base pose is its centre-of-mass frame; the named state wants the base link frame (MuJoCo's).

PyBullet reports and resets a floating base by the pose of its inertial frame (the centre of mass, turned
by the inertial orientation) and the velocity of the centre of mass.  MuJoCo's free joint is the link frame
with the velocity of the link origin.  These vectorised helpers convert between the two (numpy, quaternions
w x y z as in ``backends.rotations``; PyBullet's own order x y z w only at the API boundary).
"""

from __future__ import annotations

import numpy as np
from lapp_backends.rotations import rotate


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return q[..., [3, 0, 1, 2]]


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return q[..., [1, 2, 3, 0]]


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of (n, 4) quaternions (w x y z)."""
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=1)


def conjugate(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


class InertialFrame:
    """The base's centre of mass ``offset`` and inertial orientation ``quat`` in its link frame."""

    def __init__(self, offset: np.ndarray, quat_wxyz: np.ndarray) -> None:
        self.offset = np.asarray(offset, dtype=np.float64)
        self.quat = np.asarray(quat_wxyz, dtype=np.float64)

    def link_pose(self, com_pos: np.ndarray, com_quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Link-frame position and quaternion (n, 3), (n, 4) from the centre-of-mass pose."""
        n = len(com_pos)
        quat = quat_mul(com_quat, np.tile(conjugate(self.quat[None]), (n, 1)))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        return com_pos - rotate(quat, np.tile(self.offset, (n, 1))), quat

    def com_pose(self, pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre-of-mass position and inertial-frame quaternion from the link pose."""
        n = len(pos)
        return pos + rotate(quat, np.tile(self.offset, (n, 1))), quat_mul(quat, np.tile(self.quat, (n, 1)))

    def origin_velocity(self, com_vel: np.ndarray, ang_world: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """Velocity of the link origin: v_com + w x (origin - com)."""
        arm = -rotate(quat, np.tile(self.offset, (len(quat), 1)))
        return com_vel + np.cross(ang_world, arm)

    def com_velocity(self, origin_vel: np.ndarray, ang_world: np.ndarray, quat: np.ndarray) -> np.ndarray:
        arm = rotate(quat, np.tile(self.offset, (len(quat), 1)))
        return origin_vel + np.cross(ang_world, arm)


__all__ = ["InertialFrame", "conjugate", "quat_mul", "wxyz_to_xyzw", "xyzw_to_wxyz"]
