"""Our own MJCF, generated from the robot description, the terrain and the sim spec.

Choices that matter for honest, fast RL (see shared/robots/go2-facts.md, "honest-contact settings"):

* PD control runs inside MuJoCo as position actuators (force = kp (target - q) - kd qd, clipped to the
  torque limit by ``forcerange``), so it is recomputed every physics step without Python in the loop.
* Joint damping / friction loss come from the robot file (0 for the Go2): the PD gains set the stance.
* Feet carry priority 1, so a foot-ground contact uses the foot's stiff solref/solimp, condim 3 and
  friction.  The ground's friction (``TerrainSpec.friction``) multiplies the foot's sliding friction, and
  the ground's restitution lowers the foot contact's damping (see ``restitution_solref``).
* Robot geoms collide with the terrain only (no self-collision): contype 1 / conaffinity 0 on the robot,
  contype 0 / conaffinity 1 on the terrain.
* Sensors give everything the state needs that qpos/qvel do not: foot-site pose and velocity, and one
  net-force contact sensor per foot geom, base, hip and thigh body, and non-foot calf geom.
* Terrain geoms are geom group 0, robot geoms group 1, so ray casts can see the ground alone.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING
from xml.sax.saxutils import quoteattr

import numpy as np

if TYPE_CHECKING:
    import mujoco
    from lapp_backends.robots import Body, Geom, Robot
    from lapp_backends.terrain import Terrain

    from lapp_cli.spec.models import SimSpec

HFIELD_BASE_DEPTH = 0.5  # m of solid below the height field's lowest point
ROBOT_GROUP = 1  # geom group of the robot; the terrain is group 0 (ray casts can pick either)


def restitution_solref(restitution: float | np.ndarray, solref: tuple[float, float],
                       solimp: tuple[float, float, float]) -> np.ndarray:
    """Contact solref (..., 2) that bounces with this coefficient of restitution; e = 0 keeps ``solref``.

    MuJoCo's (timeconst, dampratio) form stiffens the spring as the damping ratio drops, which is
    unstable at RL time steps; so for e > 0 the direct form (-stiffness, -damping) keeps the stiffness of
    the critically damped contact and lowers only the damping, to the ratio z of an underdamped
    oscillator with that bounce: e = exp(-pi z / sqrt(1 - z^2)), z = -ln e / sqrt(pi^2 + ln^2 e).
    """
    e = np.clip(np.asarray(restitution, dtype=np.float64), 0.0, 0.99)
    log_e = np.log(np.where(e > 0, e, 1.0))
    zeta = -log_e / np.sqrt(math.pi**2 + log_e**2)
    scale = solimp[1] * solref[0]  # d_max * timeconst
    direct = np.stack([np.full_like(e, -1.0 / scale**2), -2.0 * zeta / scale], axis=-1)
    return np.where((e > 0)[..., None], direct, np.asarray(solref, dtype=np.float64))


def _f(values: Iterable[float]) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


@dataclass(frozen=True)
class SensorLayout:
    """Where each named sensor's values start in ``sensordata`` (filled after compiling)."""

    foot_pos: tuple[int, ...]
    foot_linvel: tuple[int, ...]
    foot_angvel: tuple[int, ...]
    foot_contact: tuple[int, ...]  # found, force xyz (world frame, on the foot)
    base_contact: tuple[int, ...]  # base and hips
    collision: tuple[int, ...]  # thighs, then each calf's non-foot geoms (two per calf for the Go2)


def geom_xml(geom: Geom, foot_friction_scale: float = 1.0, foot_solref: Iterable[float] | None = None) -> str:
    c = geom.contact
    friction = list(c.friction)
    solref = list(c.solref)
    if geom.is_foot:
        friction[0] *= foot_friction_scale
        solref = list(solref if foot_solref is None else foot_solref)
    return (f'<geom name={quoteattr(geom.name)} type="{geom.type}" size="{_f(geom.size)}" pos="{_f(geom.pos)}" '
            f'quat="{_f(geom.quat)}" friction="{_f(friction)}" condim="{c.condim}" '
            f'margin="{c.margin:.9g}" solref="{_f(solref)}" solimp="{_f(c.solimp)}" '
            f'priority="{c.priority}" contype="1" conaffinity="0" group="{ROBOT_GROUP}"/>')


def _body_xml(robot: Robot, body: Body, children: dict[str, list[Body]], sim: SimSpec, indent: str) -> str:
    lines = [f'{indent}<body name={quoteattr(body.name)} pos="{_f(body.pos)}" quat="{_f(body.quat)}">']
    inner = indent + "  "
    if body.mass > 0:
        lines.append(f'{inner}<inertial pos="{_f(body.inertial_pos)}" quat="{_f(body.inertial_quat)}" '
                     f'mass="{body.mass:.9g}" diaginertia="{_f(body.inertia)}"/>')
    joint = body.joint
    if joint is not None and joint.type == "free":
        lines.append(f"{inner}<freejoint name={quoteattr(joint.name)}/>")
    elif joint is not None:
        assert joint.range is not None
        lines.append(f'{inner}<joint name={quoteattr(joint.name)} type="hinge" axis="{_f(joint.axis)}" '
                     f'range="{_f(joint.range)}" damping="{joint.damping:.9g}" '
                     f'armature="{joint.armature:.9g}" frictionloss="{joint.frictionloss:.9g}"/>')
    foot_solref = restitution_solref(sim.terrain.restitution, robot.foot_contact.solref, robot.foot_contact.solimp)
    for geom in body.geoms:
        lines.append(inner + geom_xml(geom, sim.terrain.friction, foot_solref))
        if geom.is_foot:
            lines.append(f'{inner}<site name={quoteattr(geom.name)} pos="{_f(geom.pos)}" size="0.005"/>')
    for child in children.get(body.name, []):
        lines.append(_body_xml(robot, child, children, sim, inner))
    lines.append(f"{indent}</body>")
    return "\n".join(lines)


def _terrain_xml(terrain: Terrain, sim: SimSpec) -> tuple[str, str]:
    """(asset xml, worldbody xml) of the ground."""
    fric = f'friction="{sim.terrain.friction:.9g} 0.005 0.0001"'
    common = f'contype="0" conaffinity="1" condim="3" {fric}'
    body = [f'<geom name="ground" type="plane" size="0 0 1" {common}/>']
    for i, (cx, cy, cz, hx, hy, hz) in enumerate(terrain.boxes):
        body.append(f'<geom name="terrain_box{i}" type="box" pos="{_f((cx, cy, cz))}" '
                    f'size="{_f((hx, hy, hz))}" {common}/>')
    asset = ""
    field = terrain.hfield
    if field is not None:
        asset = (f'<hfield name="terrain" nrow="{field.nrow}" ncol="{field.ncol}" '
                 f'size="{_f((field.half_x, field.half_y, field.z_range, HFIELD_BASE_DEPTH))}"/>')
        cx, cy = field.center
        body.append(f'<geom name="terrain_hfield" type="hfield" hfield="terrain" '
                    f'pos="{_f((cx, cy, field.z0))}" {common}/>')
    return asset, "\n    ".join(body)


def option_xml(sim: SimSpec) -> str:
    s = sim.solver
    return (f'<option timestep="{sim.dt:.9g}" cone="{s.cone}" impratio="{s.impratio:.9g}" '
            f'iterations="{s.iterations}" ls_iterations="{s.ls_iterations}"/>')


def _contact_sensors(robot: Robot) -> list[tuple[str, str]]:
    """(name, "geom" | "body") of each contact sensor: feet, base and hips, thighs, calf geoms."""
    out = [(f, "geom") for f in robot.feet]
    out += [(b, "body") for b in (robot.base, *robot.hips, *robot.thighs)]
    out += [(g, "geom") for calf in robot.calves for g in robot.non_foot_geoms(calf)]
    return out


def build_mjcf(robot: Robot, sim: SimSpec, terrain: Terrain) -> str:
    """The MJCF text (height-field samples are written into the compiled model by ``compile_model``)."""
    children: dict[str, list[Body]] = {}
    for b in robot.bodies:
        children.setdefault(b.parent, []).append(b)
    bodies = "\n".join(_body_xml(robot, b, children, sim, "    ") for b in children["world"])
    c = sim.control
    actuators = "\n    ".join(
        f'<position name={quoteattr(j.name)} joint={quoteattr(j.name)} kp="{c.kp:.9g}" kv="{c.kd:.9g}" '
        f'forcerange="{_f((-j.torque_limit, j.torque_limit))}"/>'  # type: ignore[operator]
        for j in robot.actuated_joints)
    sensors = []
    for foot in robot.feet:
        sensors += [f'<framepos name="{foot}_pos" objtype="site" objname="{foot}"/>',
                    f'<framelinvel name="{foot}_linvel" objtype="site" objname="{foot}"/>',
                    f'<frameangvel name="{foot}_angvel" objtype="site" objname="{foot}"/>']
    for name, kind in _contact_sensors(robot):
        sensors.append(f'<contact name="{name}_contact" {kind}1="{name}" data="found force" reduce="netforce"/>')
    asset, ground = _terrain_xml(terrain, sim)
    return f"""<mujoco model="{robot.name}">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  {option_xml(sim)}
  <asset>
    {asset}
  </asset>
  <worldbody>
    {ground}
{bodies}
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
  <sensor>
    {chr(10).join("    " + x for x in sensors).lstrip()}
  </sensor>
</mujoco>
"""


def compile_model(robot: Robot, sim: SimSpec, terrain: Terrain) -> tuple[mujoco.MjModel, SensorLayout]:
    """Compile the MJCF, write the height field, and locate the sensors."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(build_mjcf(robot, sim, terrain))
    if terrain.hfield is not None:
        model.hfield_data[:] = terrain.hfield.data.ravel()

    def adr(name: str) -> int:
        return int(model.sensor_adr[model.sensor(name).id])

    layout = SensorLayout(
        foot_pos=tuple(adr(f"{f}_pos") for f in robot.feet),
        foot_linvel=tuple(adr(f"{f}_linvel") for f in robot.feet),
        foot_angvel=tuple(adr(f"{f}_angvel") for f in robot.feet),
        foot_contact=tuple(adr(f"{f}_contact") for f in robot.feet),
        base_contact=tuple(adr(f"{n}_contact") for n in (robot.base, *robot.hips)),
        collision=tuple(adr(f"{n}_contact") for n in
                        (*robot.thighs, *(g for c in robot.calves for g in robot.non_foot_geoms(c)))))
    return model, layout


def sensor_index(starts: Iterable[int], width: int) -> np.ndarray:
    """Column indices of ``width`` consecutive values from each start, (n, width)."""
    return np.asarray(list(starts))[:, None] + np.arange(width)[None, :]
