"""The PyBullet backend: the same Go2, terrains, control and named state as the MuJoCo backend.

* The robot is a URDF generated from ``backends/robots/<name>.toml`` at start-up (``urdf.py``).
* PD control is computed here, every physics step, in ``TORQUE_CONTROL`` after the default velocity motors
  are switched off: torque = kp (target - q) - kd qd, clipped to each joint's torque limit -- MuJoCo's
  position actuator, term for term.  PyBullet's own ``POSITION_CONTROL`` is a velocity constraint inside the
  solver whose gains are not N m/rad and N m s/rad, so the same kp/kd would not mean the same stance.
* Robots are spread over DIRECT clients, one robot per terrain tile in each client (at most
  ``MAX_ROBOTS_PER_CLIENT``), so robots of one client spawn apart: one client per 16 robots measured faster
  than one client for all (whose robots pile up on the same tiles) and than a client per robot
  (benchmarks/bench_pybullet.py).  Robots never touch each other (collision groups, ``terrain.py``).
* A NaN that reaches Bullet's collision detection disables collisions for every body in the client, so the
  joint and base velocities are checked before every physics step, and a robot with a non-finite state is
  put back at its tile centre at once (finite) and reported terminated, with ``nan_resets`` counting it.
* Resets, randomisation, commands, pushes, terminations and the per-env random streams mirror
  ``backends.mujoco.backend`` draw for draw: the same seed spawns the same robots with the same commands.
* Friction is Bullet's cone (|f_t| <= mu N) whatever ``sim.solver.cone`` says: Bullet's other choice, two
  independent directions, is a box that allows up to sqrt(2) mu N, further from both of MuJoCo's cones than
  the circle is (measured: the open-loop trot of the tests tracks MuJoCo's default pyramidal cone to a mean
  5 mm in base height with the cone, 33 mm with the box).  The other MuJoCo solver settings have no
  PyBullet meaning; Bullet's PGS runs ``SOLVER_ITERATIONS`` sweeps.

Known differences from MuJoCo (physics, not bookkeeping): Bullet's contacts are rigid (no solref/solimp
softness) and PyBullet has no joint armature (in flight, with the armature set to 0 in a copy of the robot
file, every entry of the two backends' state agrees to 3e-4; see tests/backends/pybullet/test_backend.py).  Right
after a reset the contact entries are 0 (MuJoCo reports the contacts of the spawn pose); the first step
fills them.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pybullet as p
import torch
from lapp_backends import refuse
from lapp_backends.base import StepResult
from lapp_backends.common import MAX_SPEED, BackendCore, RawReadout
from lapp_backends.pybullet.frames import InertialFrame, wxyz_to_xyzw, xyzw_to_wxyz
from lapp_backends.pybullet.support import check_supported
from lapp_backends.pybullet.terrain import ROBOT_GROUP, TERRAIN_GROUP, add_terrain
from lapp_backends.pybullet.urdf import VELOCITY_LIMIT, build_urdf
from lapp_backends.robots import Robot, load_robot
from lapp_backends.rotations import rotate, rotate_inverse

if TYPE_CHECKING:
    from lapp_cli.spec.errors import SpecProblem
    from lapp_cli.spec.models import SimSpec

GRAVITY = 9.81  # m/s^2, MuJoCo's default
SOLVER_ITERATIONS = 10  # PGS sweeps per physics step: the trot of the tests is the same from 5 to 50, 50 is ~2x slower
MAX_ROBOTS_PER_CLIENT = 16  # measured in benchmarks/bench_pybullet.py
URDF_FLAGS = p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_IMPLICIT_CYLINDER


@dataclass(frozen=True)
class LinkParams:
    index: int  # PyBullet link index, -1 for the base
    mass: float
    inertia: tuple[float, float, float]
    is_foot: bool
    friction: float  # the description's sliding friction of the link's geoms


@dataclass(frozen=True)
class Layout:
    """Where things are in every robot body (all are loaded from the same URDF)."""

    joints: list[int]  # actuated joints, in the robot description's order
    feet: list[int]  # foot links, FL FR RL RR
    foot_columns: np.ndarray  # their columns in the per-link force array (link index + 1; the base is 0)
    num_links: int
    links: list[LinkParams]
    base_columns: np.ndarray  # columns (link index + 1) whose contact is a base contact: base and hips
    penalised_columns: np.ndarray  # thighs and calves (the calf link holds the calf's non-foot geoms)
    inertial: InertialFrame  # the base's centre-of-mass frame

    @classmethod
    def discover(cls, robot: Robot, urdf: Path) -> Layout:
        cid = p.connect(p.DIRECT)
        try:
            body = p.loadURDF(str(urdf), flags=URDF_FLAGS, physicsClientId=cid)
            num_links = p.getNumJoints(body, physicsClientId=cid)
            joint_of, link_of = {}, {}
            for j in range(num_links):
                info = p.getJointInfo(body, j, physicsClientId=cid)
                joint_of[info[1].decode()] = j
                link_of[info[12].decode()] = j
            dyn = p.getDynamicsInfo(body, -1, physicsClientId=cid)
        finally:
            p.disconnect(cid)
        base = robot.body(robot.base)
        links = [LinkParams(-1, base.mass, base.inertia, False, max(g.contact.friction[0] for g in base.geoms))]
        for name, index in sorted(link_of.items(), key=lambda item: item[1]):
            if name in robot.feet:
                links.append(LinkParams(index, 0.0, (0.0, 0.0, 0.0), True, robot.geom(name).contact.friction[0]))
            else:
                b = robot.body(name)
                mu = max((g.contact.friction[0] for g in b.geoms if not g.is_foot), default=0.0)
                links.append(LinkParams(index, b.mass, b.inertia, False, mu))
        return cls(joints=[joint_of[n] for n in robot.joint_names], feet=[link_of[f] for f in robot.feet],
                   foot_columns=np.array([link_of[f] + 1 for f in robot.feet]),
                   num_links=num_links, links=links,
                   base_columns=np.array([0] + [link_of[h] + 1 for h in robot.hips]),
                   penalised_columns=np.array([link_of[b] + 1 for b in (*robot.thighs, *robot.calves)]),
                   inertial=InertialFrame(np.array(dyn[3]), xyzw_to_wxyz(np.array(dyn[4]))))


class PybulletBackend(BackendCore):
    @classmethod
    def check_supported(cls, sim: SimSpec) -> list[SpecProblem]:
        """What of ``sim`` PyBullet cannot run (``support.check_supported``)."""
        return check_supported(sim)

    def __init__(self, sim: SimSpec, device: str = "cpu", robots_per_client: int | None = None,
                 reads: Collection[str] | None = None) -> None:
        self._require_cpu(device, "PyBullet")
        refuse(check_supported(sim))
        self._setup_core(sim, load_robot(sim.robot), reads)
        per = robots_per_client or min(self.terrain.num_tiles, MAX_ROBOTS_PER_CLIENT)
        self.robots_per_client = max(1, min(per, self.num_envs))
        self.urdf = build_urdf(self.robot)
        self._setup_constants()
        self._setup_state()
        self.client_of = np.arange(self.num_envs) // self.robots_per_client  # env -> client number
        self.bodies = np.zeros(self.num_envs, dtype=np.int64)  # env -> body id in its client
        self.clients: list[int] = []
        folder = Path(tempfile.mkdtemp(prefix="lapp-pybullet-"))
        try:  # PyBullet loads URDFs from files only; the file is not needed once the robots are loaded
            self._urdf_path = folder / f"{self.robot.name}.urdf"
            self._urdf_path.write_text(self.urdf, encoding="utf-8")
            self.layout = Layout.discover(self.robot, self._urdf_path)
            for k in range(int(self.client_of[-1]) + 1):
                self.clients.append(self._build_client(k))
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        self.reset()

    # ------------------------------------------------------------------ setup
    def _setup_constants(self) -> None:
        sim = self.sim
        self._torque_limit = np.array([j.torque_limit for j in self.robot.actuated_joints], dtype=np.float64)
        # per-env contact and mass parameters: the description and terrain spec, or the randomisation draws
        n = self.num_envs
        self.ground_friction = np.full(n, sim.terrain.friction)
        self.restitution = np.full(n, sim.terrain.restitution)
        self.mass_scale = np.ones(n)
        self.added_mass = np.zeros(n)

    def _setup_state(self) -> None:
        super()._setup_state()
        n = self.num_envs
        self._target = np.tile(self.default_joint_pos, (n, 1))
        self._tau = np.zeros((n, self.num_actions))
        self._nan = np.zeros(n, dtype=bool)  # a non-finite state was caught during this policy step
        self._calm = np.ones(n, dtype=bool)  # every speed of the last readout below MAX_SPEED

    # ------------------------------------------------------------------ clients and robots
    def _build_client(self, k: int) -> int:
        """A DIRECT client with the terrain and the robots of client number ``k``."""
        cid = p.connect(p.DIRECT)
        p.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=self.sim.dt, numSubSteps=0, numSolverIterations=SOLVER_ITERATIONS,
                                    enableConeFriction=1,  # see the module docstring
                                    deterministicOverlappingPairs=1, physicsClientId=cid)
        add_terrain(cid, self.terrain)
        for env in np.flatnonzero(self.client_of == k):
            self.bodies[env] = self._load_robot(cid)
            self._apply_model(int(env), cid)
        return cid

    def _load_robot(self, cid: int) -> int:
        lay = self.layout
        body = p.loadURDF(str(self._urdf_path), flags=URDF_FLAGS, physicsClientId=cid)
        for link in range(-1, lay.num_links):
            p.setCollisionFilterGroupMask(body, link, ROBOT_GROUP, TERRAIN_GROUP, physicsClientId=cid)
            p.changeDynamics(body, link, linearDamping=0.0, angularDamping=0.0, maxJointVelocity=VELOCITY_LIMIT,
                             physicsClientId=cid)
        joints = self.robot.actuated_joints
        for index, joint in zip(lay.joints, joints, strict=True):
            p.changeDynamics(body, index, jointDamping=joint.damping, physicsClientId=cid)
        # default velocity motors off; a zero-velocity motor capped at the friction loss is Coulomb friction
        p.setJointMotorControlArray(body, lay.joints, p.VELOCITY_CONTROL, targetVelocities=[0.0] * len(joints),
                                    forces=[j.frictionloss for j in joints], physicsClientId=cid)
        return int(body)

    def _apply_model(self, env: int, cid: int) -> None:
        """Friction, restitution and mass of one robot from its per-env parameters."""
        body = int(self.bodies[env])
        ground, e = float(self.ground_friction[env]), float(self.restitution[env])
        scale, added = float(self.mass_scale[env]), float(self.added_mass[env])
        for link in self.layout.links:
            # the ground is 1 and Bullet multiplies: a foot gets foot mu x ground (MuJoCo's priority-1 foot),
            # any other link max(its mu, ground) (MuJoCo's rule for equal priorities); only feet bounce
            friction = link.friction * ground if link.is_foot else max(link.friction, ground)
            p.changeDynamics(body, link.index, lateralFriction=friction, restitution=e if link.is_foot else 0.0,
                             physicsClientId=cid)
            if link.mass <= 0:
                continue
            mass, inertia_scale = link.mass * scale, scale
            if link.index == -1 and added:
                inertia_scale *= (mass + added) / mass  # same shape, heavier
                mass += added
            inertia = [v * inertia_scale for v in link.inertia]
            p.changeDynamics(body, link.index, mass=mass, localInertiaDiagonal=inertia, physicsClientId=cid)

    # ------------------------------------------------------------------ protocol
    def reset(self, ids: torch.Tensor | np.ndarray | None = None) -> None:
        rows = self._rows(ids)
        if not len(rows):
            return
        self._randomize_model(rows)
        self._spawn(rows)
        self._read(rows, contacts=False)
        self._start_episodes(rows)

    def step(self, actions: torch.Tensor) -> StepResult:
        self._begin_step(actions)
        self._push()

        self._nan[:] = False
        for _ in range(self.decimation):
            self._physics_step()
        everyone = np.arange(self.num_envs)
        finite = self._read(everyone, contacts=True)
        if not finite.all():
            self._park(np.flatnonzero(~finite))
        failed = self._nan | ~finite | ~self._calm
        return self._finish_step(failed)

    def close(self) -> None:
        for cid in self.clients:
            if p.isConnected(cid):
                p.disconnect(cid)
        self.clients = []

    # ------------------------------------------------------------------ physics
    def _joint_states(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q, qd = np.empty((len(rows), self.num_actions)), np.empty((len(rows), self.num_actions))
        joints, clients, client_of, bodies = self.layout.joints, self.clients, self.client_of, self.bodies
        for i, env in enumerate(rows):
            states = p.getJointStates(int(bodies[env]), joints, physicsClientId=clients[client_of[env]])
            q[i] = [js[0] for js in states]
            qd[i] = [js[1] for js in states]
        return q, qd

    def _pd(self, q: np.ndarray, qd: np.ndarray, target: np.ndarray) -> np.ndarray:
        c = self.sim.control
        return np.clip(c.kp * (target - q) - c.kd * qd, -self._torque_limit, self._torque_limit)

    def _physics_step(self) -> None:
        """One physics step of every client: the PD law on the current joint state, then the solver."""
        everyone = np.arange(self.num_envs)
        joints, clients, client_of, bodies = self.layout.joints, self.clients, self.client_of, self.bodies
        q, qd = self._joint_states(everyone)
        base = np.array([p.getBaseVelocity(int(bodies[env]), physicsClientId=clients[client_of[env]])
                         for env in everyone]).reshape(self.num_envs, 6)
        bad = ~(np.isfinite(q).all(axis=1) & np.isfinite(qd).all(axis=1) & np.isfinite(base).all(axis=1))
        if bad.any():  # before Bullet sees it: a NaN body breaks collision detection for its whole client
            rows = np.flatnonzero(bad)
            self._park(rows)
            self._nan[rows] = True
            q[rows], qd[rows] = self.default_joint_pos, 0.0
        self._tau = self._pd(q, qd, self._target)
        for env in everyone:
            p.setJointMotorControlArray(int(bodies[env]), joints, p.TORQUE_CONTROL, forces=self._tau[env],
                                        physicsClientId=clients[client_of[env]])
        for cid in clients:
            p.stepSimulation(physicsClientId=cid)

    def _park(self, rows: np.ndarray) -> None:
        """Put robots with a broken state back at their tile centre, at rest, until the caller resets them."""
        xy = self.terrain.origins[rows % self.terrain.num_tiles]
        pos = np.column_stack([xy, self.terrain.height(xy[:, 0], xy[:, 1]) + self.sim.init.base_height])
        n = len(rows)
        self._place(rows, pos, np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), np.tile(self.default_joint_pos, (n, 1)),
                    np.zeros((n, 3)), np.zeros((n, 3)))

    def _push(self) -> None:
        kicks = self._push_kicks()
        if kicks is None:
            return
        due, kick = kicks
        for env, (dx, dy) in zip(due, kick, strict=True):
            cid, body = self.clients[self.client_of[env]], int(self.bodies[env])
            lin, ang = p.getBaseVelocity(body, physicsClientId=cid)
            p.resetBaseVelocity(body, [lin[0] + dx, lin[1] + dy, lin[2]], ang, physicsClientId=cid)

    # ------------------------------------------------------------------ resets
    def _spawn(self, rows: np.ndarray) -> None:
        """Pose, velocity and joints of fresh episodes, drawn exactly as the MuJoCo backend draws them."""
        spawn = self._draw_spawn(rows)
        self._place(rows, spawn.pos, spawn.quat, spawn.joints, spawn.base_vel[:, :3], spawn.base_vel[:, 3:])
        self._target[rows] = self.default_joint_pos

    def _place(self, rows: np.ndarray, pos: np.ndarray, quat: np.ndarray, joints: np.ndarray, lin: np.ndarray,
               ang_body: np.ndarray) -> None:
        """Write base link poses (w x y z), MuJoCo-style free-joint velocities and joint angles into PyBullet."""
        ang = rotate(quat, ang_body)
        frame = self.layout.inertial
        com_pos, com_quat = frame.com_pose(pos, quat)
        com_vel = frame.com_velocity(lin, ang, quat)
        com_quat = wxyz_to_xyzw(com_quat)
        for i, env in enumerate(rows):
            cid, body = self.clients[self.client_of[env]], int(self.bodies[env])
            p.resetBasePositionAndOrientation(body, com_pos[i], com_quat[i], physicsClientId=cid)
            p.resetBaseVelocity(body, com_vel[i], ang[i], physicsClientId=cid)
            p.resetJointStatesMultiDof(body, self.layout.joints, targetValues=[[v] for v in joints[i]],
                                       targetVelocities=[[0.0]] * self.num_actions, physicsClientId=cid)

    def _randomize_model(self, rows: np.ndarray) -> None:
        rand, st = self.sim.randomization, self._streams
        changed = False
        if rand.friction is not None:
            self.ground_friction[rows] = st.uniform(rows, *rand.friction, 1)[:, 0]
            changed = True
        if rand.restitution is not None:
            self.restitution[rows] = st.uniform(rows, *rand.restitution, 1)[:, 0]
            changed = True
        if rand.mass_scale is not None or rand.added_mass is not None:
            self.mass_scale[rows] = st.uniform(rows, *(rand.mass_scale or (1.0, 1.0)), 1)[:, 0]
            self.added_mass[rows] = st.uniform(rows, *(rand.added_mass or (0.0, 0.0)), 1)[:, 0]
            changed = True
        if changed:
            for env in rows:
                self._apply_model(int(env), self.clients[self.client_of[env]])

    # ------------------------------------------------------------------ state
    def _read_raw(self, rows: np.ndarray, contacts: bool) -> dict[str, np.ndarray]:
        """The simulator's state of ``rows`` in arrays (PyBullet's frames), contact forces summed per link."""
        n, lay = len(rows), self.layout
        raw = {"com_pos": np.empty((n, 3)), "com_quat": np.empty((n, 4)), "com_vel": np.empty((n, 3)),
               "ang": np.empty((n, 3)), "foot_pos": np.empty((n, 4, 3)), "foot_vel": np.empty((n, 4, 3)),
               "foot_ang": np.empty((n, 4, 3)), "force": np.zeros((n, lay.num_links + 1, 3))}
        hits: list[tuple[float, ...]] = []
        for i, env in enumerate(rows):
            cid, body = self.clients[self.client_of[env]], int(self.bodies[env])
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            raw["com_pos"][i], raw["com_quat"][i] = pos, quat
            raw["com_vel"][i], raw["ang"][i] = p.getBaseVelocity(body, physicsClientId=cid)
            feet = p.getLinkStates(body, lay.feet, computeLinkVelocity=1, computeForwardKinematics=1,
                                   physicsClientId=cid)
            raw["foot_pos"][i] = [f[4] for f in feet]  # link frame = sphere centre
            raw["foot_vel"][i] = [f[6] for f in feet]
            raw["foot_ang"][i] = [f[7] for f in feet]
            if contacts:
                # force on the robot: normal force along the normal on the ground, plus both friction directions
                hits += [(i, c[3] + 1, c[9], *c[7], c[10], *c[11], c[12], *c[13])
                         for c in p.getContactPoints(bodyA=body, physicsClientId=cid)]
        if hits:
            h = np.array(hits)
            force = h[:, 2:3] * h[:, 3:6] + h[:, 6:7] * h[:, 7:10] + h[:, 10:11] * h[:, 11:14]
            np.add.at(raw["force"], (h[:, 0].astype(np.int64), h[:, 1].astype(np.int64)), force)
        raw["q"], raw["qd"] = self._joint_states(rows)
        return raw

    def _read(self, rows: np.ndarray, contacts: bool) -> np.ndarray:
        """Instantaneous entries of the state for ``rows``; returns which rows were finite."""
        raw = self._read_raw(rows, contacts)
        ok = np.ones(len(rows), dtype=bool)
        for arr in raw.values():
            ok &= np.isfinite(arr.reshape(len(rows), -1)).all(axis=1)
        lay, force = self.layout, raw["force"]
        q, qd = raw["q"], raw["qd"]
        if not contacts:  # a fresh episode: the torques the PD law gives at the spawn pose (MuJoCo's forward)
            self._tau[rows] = self._pd(q, qd, self._target[rows])
        with np.errstate(invalid="ignore", over="ignore"):
            pos, quat = lay.inertial.link_pose(raw["com_pos"], xyzw_to_wxyz(raw["com_quat"]))
            ang_w = raw["ang"]
            lin_w = lay.inertial.origin_velocity(raw["com_vel"], ang_w, quat)
            ang_b = rotate_inverse(quat, ang_w)
            speed = np.concatenate([lin_w, ang_b, qd], axis=1).astype(np.float32)  # as the state holds them
            self._calm[rows] = np.abs(speed).max(axis=1) < MAX_SPEED
        self._fill(rows, RawReadout(
            base_pos=pos, base_quat=quat, lin_vel_world=lin_w, ang_vel_body=ang_b, ang_vel_world=ang_w,
            foot_pos=raw["foot_pos"], foot_vel=raw["foot_vel"], foot_ang=raw["foot_ang"],
            foot_force=force[:, lay.foot_columns], q=q, qd=qd, torques=self._tau[rows],
            base_forces=force[:, lay.base_columns], collision_forces=force[:, lay.penalised_columns]))
        return ok

    def __repr__(self) -> str:
        return (f"PybulletBackend(robot={self.robot.name!r}, terrain={self.terrain.kind!r}, "
                f"num_envs={self.num_envs}, clients={len(self.clients)})")

    def info(self) -> dict[str, Any]:
        """What a benchmark or a run log wants to know about this simulation."""
        return {"robot": self.robot.name, "terrain": self.terrain.kind, "num_envs": self.num_envs,
                "clients": len(self.clients), "robots_per_client": self.robots_per_client, "dt": self.sim.dt,
                "decimation": self.decimation, "solver_iterations": SOLVER_ITERATIONS, "friction": "cone"}
