"""A fixed-base robot built from a MuJoCo model, on the MuJoCo batch: the articulated family's backend.

The robot is either its own MJCF file (``robot.mjcf``; lapp adds a PD position actuator per driven joint, the
control spec's gains and the joint's torque limit) or copies of a packaged model (``[[part]]`` tables, the
Shadow Hands: ``lapp_backends.mujoco.parts`` composes them and keeps the model's own actuators).  To either
come the task's objects (``sim.objects``: free or fixed bodies of our own geoms, drawn at reset), one mocap
body per family entity (a goal marker that touches nothing) and the control time step.  Each step reads the
driven joints, the points and free bodies the kept state entries name into a ``JointReadout``;
``BackendCore._fill_joints`` does the rest.  Stepping, failure detection and rendering are the legged
backend's.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from lapp_backends.common import JointReadout, like
from lapp_backends.mujoco.backend import MujocoBackend
from lapp_backends.rotations import euler_quat, namespace, yaw_then_tilt

if TYPE_CHECKING:
    from lapp_cli.spec.models import ObjectSpec

GOAL_RADIUS = 0.02  # m: the drawn size of an entity's marker
POINT_SOURCES = ("site_pos", "entity_pos", "position", "distance", "site_to_entity")
FREE_SOURCES = ("body_quat", "body_rpy", "body_lin_vel", "body_ang_vel")


def add_objects(spec: mujoco.MjSpec, objects: Mapping[str, ObjectSpec]) -> None:
    """The task's objects as bodies of the world: each with a free joint unless fixed, its geoms (colliding
    with the robot, the floor and each other) and its sites, ``NAME:center`` at its origin."""
    for name, obj in objects.items():
        body = spec.worldbody.add_body(name=name, pos=list(obj.pos), quat=list(yaw_then_tilt(np.array([obj.euler]))[0]))
        if not obj.fixed:
            body.add_freejoint(name=f"{name}:free")
        for i, g in enumerate(obj.geoms):
            size = [*g.size, *[0.0] * (3 - len(g.size))]
            body.add_geom(name=f"{name}:geom{i}", type=getattr(mujoco.mjtGeom, f"mjGEOM_{g.type.upper()}"),
                          size=size, pos=list(g.pos), quat=list(euler_quat(g.euler)), density=g.density,
                          rgba=list(g.rgba), friction=[obj.friction, 0.005, 0.0001], contype=1, conaffinity=1,
                          condim=4)
        for site, pos in {"center": (0.0, 0.0, 0.0), **obj.sites}.items():
            body.add_site(name=f"{name}:{site}", pos=list(pos), size=[0.005, 0, 0], rgba=[0.2, 0.8, 0.2, 0.0])


class ArticulatedBackend(MujocoBackend):
    index_arrays = ("_qpos_adr", "_dof_adr")

    def _model_spec(self) -> mujoco.MjSpec:
        """The robot's own model; lapp adds a position actuator per driven joint to it."""
        spec = mujoco.MjSpec.from_file(str(self.robot.mjcf))
        if spec.actuators:  # ctrl is lapp's PD targets, one per driven joint in action order
            raise ValueError(f"{self.robot.mjcf}: has actuators of its own; lapp adds one position actuator per "
                             "[[joint]] of the robot description, so remove them from the model")
        return spec

    def _compile(self) -> mujoco.MjModel:
        robot, sim = self.robot, self.sim
        if self.family.base != "fixed":
            raise ValueError(f"robot {robot.name!r}: a robot built from a MuJoCo model must be of a fixed-base "
                             f"family (the {self.family.name} family has base = {self.family.base!r})")
        spec = self._model_spec()
        spec.option.timestep = sim.dt
        spec.option.impratio = sim.solver.impratio
        spec.option.iterations = sim.solver.iterations
        spec.option.ls_iterations = sim.solver.ls_iterations
        driven = {a.target for a in spec.actuators}
        for joint in robot.actuated_joints:
            if joint.name in driven:  # a packaged model's own actuator drives it
                continue
            actuator = spec.add_actuator(name=f"lapp_{joint.name}", target=joint.name,
                                         trntype=mujoco.mjtTrn.mjTRN_JOINT)
            actuator.set_to_position(kp=sim.control.kp, kv=sim.control.kd)
            if joint.torque_limit is not None:
                actuator.forcelimited = True
                actuator.forcerange = [-joint.torque_limit, joint.torque_limit]
            if joint.type == "slide" and joint.range is not None:  # a mount's target stays inside its travel
                actuator.ctrllimited = True
                actuator.ctrlrange = list(joint.range)
        add_objects(spec, sim.objects)
        for name in self.family.entities:
            body = spec.worldbody.add_body(name=f"entity_{name}", mocap=True)
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[GOAL_RADIUS, 0, 0], contype=0, conaffinity=0,
                          rgba=[0.9, 0.2, 0.2, 0.6])
        return spec.compile()

    def _setup_constants(self) -> None:
        model = self.model
        joints = [model.joint(j.name) for j in self.robot.actuated_joints]
        self._qpos_adr = np.array([int(model.jnt_qposadr[j.id]) for j in joints])
        self._dof_adr = np.array([int(model.jnt_dofadr[j.id]) for j in joints])
        for joint, described in zip(joints, self.robot.actuated_joints, strict=True):
            limited = model.jnt_limited[joint.id]
            if described.range is not None and not (limited and np.allclose(model.jnt_range[joint.id],
                                                                               described.range, atol=1e-6)):
                raise ValueError(f"{self.robot.mjcf or self.robot.source}: joint {joint.name!r} has range "
                                 f"{tuple(model.jnt_range[joint.id]) if limited else 'none'} rad in the model and "
                                 f"{described.range} in {self.robot.source.name} (a model in degrees needs "
                                 '<compiler angle="radian"/> or ranges in radians)')
        actuated = [int(model.actuator_trnid[i, 0]) for i in range(model.nu)]
        if actuated != [j.id for j in joints]:  # ctrl is written in action order
            raise ValueError(f"{self.robot.source}: the model's actuators drive joints "
                             f"{[model.joint(i).name for i in actuated]}, not the robot description's "
                             f"{[j.name for j in joints]} in that order")
        self._setup_readout()
        self._mocap = {name: int(model.body_mocapid[model.body(f"entity_{name}").id]) for name in self.family.entities}
        self._site_xpos, self._xpos, self._mocap_pos = (self._array(n) for n in ("site_xpos", "xpos", "mocap_pos"))
        self._setup_objects()

    def _setup_readout(self) -> None:
        """Which sites, bodies and free bodies the kept entries read, each checked against the model.  Asked
        for every entry (reads None), it keeps those this scene has (a task's objects decide which)."""
        model = self.model
        if self._reads_all:
            self._kept = [n for n in self._kept if not self._unresolved([self.family[n]])]
        kept = [self.family[n] for n in self._kept]
        names = {n for v in kept if v.source in POINT_SOURCES for n in v.target.replace(">", ",").split(",")}
        names -= set(self.family.entities)
        free_bodies = {v.target for v in kept if v.source in FREE_SOURCES}
        where = (f"the scene of {self.robot.source.name}" +
                 (f" and sim.objects ({', '.join(self.sim.objects)})" if self.sim.objects else ""))
        missing = self._unresolved(kept)
        if missing:
            readers = sorted(v.name for v in kept if any(m in v.target.replace(">", ",").split(",") for m in missing))
            raise ValueError(f"the task reads {', '.join(readers)}, which need {sorted(missing)}: {where} has no "
                             "such site, body or free object")
        is_site = {n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n) >= 0 for n in names}
        self._site_ids = {n: model.site(n).id for n in names if is_site[n]}
        self._body_ids = {n: model.body(n).id for n in names if not is_site[n]}
        self._free_adr = {n: (int(model.jnt_qposadr[model.joint(f"{n}:free").id]),
                              int(model.jnt_dofadr[model.joint(f"{n}:free").id])) for n in free_bodies}

    def _unresolved(self, entries: list) -> list[str]:  # list[StateVar]
        """The sites, bodies and free objects ``entries`` name that the model lacks."""
        model, found = self.model, mujoco.mj_name2id
        names = {n for v in entries if v.source in POINT_SOURCES for n in v.target.replace(">", ",").split(",")}
        names -= set(self.family.entities)
        missing = [n for n in names if found(model, mujoco.mjtObj.mjOBJ_SITE, n) < 0
                   and found(model, mujoco.mjtObj.mjOBJ_BODY, n) < 0]
        free = {v.target for v in entries if v.source in FREE_SOURCES}
        return sorted(missing + [n for n in free if found(model, mujoco.mjtObj.mjOBJ_JOINT, f"{n}:free") < 0])

    def _setup_objects(self) -> None:
        """Where each free object's pose starts in qpos, and its spawn box."""
        model = self.model
        self._objects = [(int(model.jnt_qposadr[model.joint(f"{name}:free").id]),
                          int(model.jnt_dofadr[model.joint(f"{name}:free").id]), obj)
                         for name, obj in self.sim.objects.items() if not obj.fixed]

    def _push(self) -> None:  # a fixed base is not pushed
        return

    def _randomize_model(self, rows: np.ndarray) -> None:  # the task loader rejects randomisation here
        return

    def _spawn(self, rows: np.ndarray) -> None:
        qpos, at = self._qpos, self._fill_rows(rows)
        qpos[at[:, None], self._qpos_adr[None, :]] = like(qpos, self._draw_joints(rows))
        self._qvel[rows] = 0.0
        for qadr, _, obj in self._objects:
            pos = np.asarray(obj.pos) + self._streams.uniform(rows, -np.asarray(obj.spread), np.asarray(obj.spread), 3)
            euler = np.tile(np.asarray(obj.euler, dtype=np.float64), (len(rows), 1))
            euler[:, 2] += self._streams.uniform(rows, -obj.yaw_spread, obj.yaw_spread, 1)[:, 0]
            qpos[rows, qadr:qadr + 3] = like(qpos, pos)
            qpos[rows, qadr + 3:qadr + 7] = like(qpos, yaw_then_tilt(euler))
        for name, pos in self._draw_entities(rows).items():
            self._mocap_pos[rows, self._mocap[name]] = like(self._mocap_pos, pos)
        self._ctrl[rows] = like(self._ctrl, self.default_joint_pos)

    def _read(self, rows: np.ndarray | slice) -> None:
        qpos, qvel = self._qpos[rows], self._qvel[rows]
        xpos, bpos, mocap = self._site_xpos[rows], self._xpos[rows], self._mocap_pos[rows]
        self._fill_joints(rows, JointReadout(
            q=qpos[:, self._qpos_adr], qd=qvel[:, self._dof_adr], torques=self._actuator_force[rows],
            sites={s: xpos[:, i] for s, i in self._site_ids.items()},
            entities={name: mocap[:, i] for name, i in self._mocap.items()},
            bodies={b: bpos[:, i] for b, i in self._body_ids.items()},
            free={b: namespace(qpos).concat([qpos[:, q:q + 7], qvel[:, d:d + 6]], axis=1)
                  for b, (q, d) in self._free_adr.items()}))

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(robot={self.robot.name!r}, family={self.family.name!r}, "
                f"num_envs={self.num_envs})")

