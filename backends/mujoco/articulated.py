"""A fixed-base robot given as its own MJCF file, on the MuJoCo batch: the articulated family's backend.

The robot description names the file and the joints lapp drives; this adds a PD position actuator per
driven joint (the control spec's gains, the joint's torque limit), one mocap body per family entity (a goal
marker that touches nothing) and the control time step.  Each step reads the driven joints, the sites the
family's state names and the entities into a ``JointReadout``; ``BackendCore._fill_joints`` does the rest.
Stepping, failure detection and rendering are the legged backend's.
"""

from __future__ import annotations

import mujoco
import numpy as np
from lapp_backends.common import JointReadout
from lapp_backends.mujoco.backend import MujocoBackend

GOAL_RADIUS = 0.02  # m: the drawn size of an entity's marker


class ArticulatedBackend(MujocoBackend):
    def _compile(self) -> mujoco.MjModel:
        robot, sim = self.robot, self.sim
        if self.family.base != "fixed":
            raise ValueError(f"robot {robot.name!r}: a robot given as robot.mjcf must be of a fixed-base family "
                             f"(the {self.family.name} family has base = {self.family.base!r})")
        spec = mujoco.MjSpec.from_file(str(robot.mjcf))
        if spec.actuators:  # ctrl is lapp's PD targets, one per driven joint in action order
            raise ValueError(f"{robot.mjcf}: has actuators of its own; lapp adds one position actuator per "
                             "[[joint]] of the robot description, so remove them from the model")
        spec.option.timestep = sim.dt
        spec.option.impratio = sim.solver.impratio
        spec.option.iterations = sim.solver.iterations
        spec.option.ls_iterations = sim.solver.ls_iterations
        for joint in robot.actuated_joints:
            actuator = spec.add_actuator(name=f"lapp_{joint.name}", target=joint.name,
                                         trntype=mujoco.mjtTrn.mjTRN_JOINT)
            actuator.set_to_position(kp=sim.control.kp, kv=sim.control.kd)
            if joint.torque_limit is not None:
                actuator.forcelimited = True
                actuator.forcerange = [-joint.torque_limit, joint.torque_limit]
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
                raise ValueError(f"{self.robot.mjcf}: joint {joint.name!r} has range "
                                 f"{tuple(model.jnt_range[joint.id]) if limited else 'none'} rad in the model and "
                                 f"{described.range} in {self.robot.source.name} (a model in degrees needs "
                                 '<compiler angle="radian"/> or ranges in radians)')
        sites = {v.target for v in self.family.values() if v.source == "site_pos"}
        sites |= {v.target.partition(">")[0] for v in self.family.values() if v.source == "site_to_entity"}
        missing = [s for s in sites if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, s) < 0]
        if missing:
            raise ValueError(f"{self.robot.mjcf}: the {self.family.name} family reads site(s) {missing}, which "
                             "the model does not have")
        self._site_ids = {s: model.site(s).id for s in sites}
        self._mocap = {name: int(model.body_mocapid[model.body(f"entity_{name}").id]) for name in self.family.entities}
        self._site_xpos = self.batch.bind("site_xpos")
        self._mocap_pos = self.batch.bind("mocap_pos")

    def _push(self) -> None:  # a fixed base is not pushed
        return

    def _randomize_model(self, rows: np.ndarray) -> None:  # the task loader rejects randomisation here
        return

    def _spawn(self, rows: np.ndarray) -> None:
        self._qpos[rows[:, None], self._qpos_adr[None, :]] = self._draw_joints(rows)
        self._qvel[rows] = 0.0
        for name, pos in self._draw_entities(rows).items():
            self._mocap_pos[rows, self._mocap[name]] = pos
        self._ctrl[rows] = self.default_joint_pos

    def _read(self, rows: np.ndarray | slice) -> None:
        qpos, qvel = self._qpos[rows], self._qvel[rows]
        xpos, mocap = self._site_xpos[rows], self._mocap_pos[rows]
        self._fill_joints(rows, JointReadout(
            q=qpos[:, self._qpos_adr], qd=qvel[:, self._dof_adr], torques=self._actuator_force[rows],
            sites={s: xpos[:, i] for s, i in self._site_ids.items()},
            entities={name: mocap[:, i] for name, i in self._mocap.items()}))

    def __repr__(self) -> str:
        return f"ArticulatedBackend(robot={self.robot.name!r}, family={self.family.name!r}, num_envs={self.num_envs})"
