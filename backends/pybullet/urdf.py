"""A URDF generated from the robot description (backends/robots/*.toml): primitives only, no meshes.

Choices, so that PyBullet sees the robot the MuJoCo model is compiled from:

* Each body becomes a link with its mass, centre of mass and principal inertia in the frame of
  ``inertial_quat`` (loaded with ``URDF_USE_INERTIA_FROM_FILE``, else PyBullet guesses inertia from the shapes).
* Each foot sphere becomes a massless link on a fixed joint at the sphere's centre, so a contact point names
  the foot (PyBullet reports contacts per link, not per shape) and the link frame is the MuJoCo foot site.
* Cylinders stay cylinders (load with ``URDF_USE_IMPLICIT_CYLINDER``); quaternions (w x y z) become URDF
  fixed-axis roll-pitch-yaw.
* Joint damping and friction loss come from the description; armature has no URDF/PyBullet counterpart.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING
from xml.sax.saxutils import quoteattr

if TYPE_CHECKING:
    from lapp_backends.robots import Body, Geom, Robot

VELOCITY_LIMIT = 1000.0  # rad/s written into the URDF; the explosion check catches anything near it


def quat_to_rpy(quat: tuple[float, ...]) -> tuple[float, float, float]:
    """URDF roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a w x y z quaternion, gimbal-lock safe."""
    w, x, y, z = quat
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    r00, r10, r20 = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)
    r21, r22 = 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    r01, r11 = 2 * (x * y - w * z), 1 - 2 * (x * x + z * z)
    cos_pitch = math.hypot(r00, r10)
    pitch = math.atan2(-r20, cos_pitch)
    if cos_pitch < 1e-9:  # pitch = +-90 deg: only roll - yaw (or roll + yaw) is defined; put it all in yaw
        return 0.0, pitch, math.atan2(-r01, r11)
    return math.atan2(r21, r22), pitch, math.atan2(r10, r00)


def _f(values: tuple[float, ...] | list[float]) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _origin(pos: tuple[float, ...], quat: tuple[float, ...]) -> str:
    return f'<origin xyz="{_f(pos)}" rpy="{_f(quat_to_rpy(quat))}"/>'


def _shape(geom: Geom) -> str:
    s = geom.size
    if geom.type == "box":
        return f'<box size="{_f([2 * v for v in s])}"/>'
    if geom.type == "cylinder":
        return f'<cylinder radius="{s[0]:.9g}" length="{2 * s[1]:.9g}"/>'
    if geom.type == "sphere":
        return f'<sphere radius="{s[0]:.9g}"/>'
    raise ValueError(f"geom {geom.name!r}: type {geom.type!r} has no URDF primitive")


def _collision(geom: Geom, at_origin: bool = False) -> str:
    origin = _origin((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)) if at_origin else _origin(geom.pos, geom.quat)
    return f"<collision name={quoteattr(geom.name)}>{origin}<geometry>{_shape(geom)}</geometry></collision>"


def _link(body: Body) -> str:
    parts = [f"<link name={quoteattr(body.name)}>"]
    parts.append(f'<inertial>{_origin(body.inertial_pos, body.inertial_quat)}<mass value="{body.mass:.9g}"/>'
                 f'<inertia ixx="{body.inertia[0]:.9g}" iyy="{body.inertia[1]:.9g}" izz="{body.inertia[2]:.9g}" '
                 f'ixy="0" ixz="0" iyz="0"/></inertial>')
    parts += [_collision(g) for g in body.geoms if not g.is_foot]
    parts.append("</link>")
    return "".join(parts)


def _foot(body: Body, geom: Geom) -> str:
    link = (f'<link name={quoteattr(geom.name)}><inertial><origin xyz="0 0 0"/><mass value="0"/>'
            f'<inertia ixx="0" iyy="0" izz="0" ixy="0" ixz="0" iyz="0"/></inertial>'
            f"{_collision(geom, at_origin=True)}</link>")
    joint = (f'<joint name={quoteattr(geom.name + "_fixed")} type="fixed"><parent link={quoteattr(body.name)}/>'
             f"<child link={quoteattr(geom.name)}/>{_origin(geom.pos, geom.quat)}</joint>")
    return link + joint


def _joint(body: Body) -> str:
    j = body.joint
    if j is None:
        kind, extra = "fixed", ""
    else:
        assert j.range is not None and j.torque_limit is not None
        kind = "revolute"
        extra = (f'<axis xyz="{_f(j.axis)}"/><limit lower="{j.range[0]:.9g}" upper="{j.range[1]:.9g}" '
                 f'effort="{j.torque_limit:.9g}" velocity="{VELOCITY_LIMIT:.9g}"/>'
                 f'<dynamics damping="{j.damping:.9g}" friction="{j.frictionloss:.9g}"/>')
    name = j.name if j is not None else f"{body.name}_fixed"
    return (f"<joint name={quoteattr(name)} type=\"{kind}\"><parent link={quoteattr(body.parent)}/>"
            f"<child link={quoteattr(body.name)}/>{_origin(body.pos, body.quat)}{extra}</joint>")


def build_urdf(robot: Robot) -> str:
    """The URDF text of ``robot``; the root body (free joint to the world) is the URDF's base link."""
    roots = [b for b in robot.bodies if b.parent == "world"]
    if len(roots) != 1 or roots[0].joint is None or roots[0].joint.type != "free":
        raise ValueError(f"robot {robot.name!r}: expected one free-floating root body")
    parts = [f'<?xml version="1.0"?>\n<robot name={quoteattr(robot.name)}>']
    for body in robot.bodies:
        parts.append(_link(body))
        if body is not roots[0]:
            parts.append(_joint(body))
        parts += [_foot(body, g) for g in body.geoms if g.is_foot]
    parts.append("</robot>")
    return "\n".join(parts) + "\n"


__all__ = ["build_urdf", "quat_to_rpy"]
