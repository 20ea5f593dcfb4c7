"""The MuJoCo backend: many Go2s stepped by ``mujoco.batch.Batch``, filling the named state.

Per policy step the Python work is a fixed number of vectorised numpy operations, whatever num_envs:
write the PD targets into ``ctrl``, one ``Batch.step`` call of ``decimation`` substeps (the PD law runs
in MuJoCo's position actuators), then read ``qpos``/``qvel``/``sensordata`` into float32 arrays that
``state`` exposes to torch without copies (``torch.from_numpy``).

The batch is persistent and each step ends with the position and velocity stages computed at the new
state (free there: the next step continues from them), so positions, velocities and contact detection
in ``state`` are current; contact forces and ``torques`` are those of the last physics substep.
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import torch
from lapp_backends.base import StepResult
from lapp_backends.common import (
    begin_step,
    draw_spawn,
    env_rows,
    finish_step,
    ground_height_tensor,
    start_episodes,
    update_previous_step_entries,
)
from lapp_backends.mujoco.model import compile_model, restitution_solref, sensor_index
from lapp_backends.robots import Robot, load_robot
from lapp_backends.rotations import gravity_in_body, rotate, rotate_inverse, rpy
from lapp_backends.streams import EnvStreams
from lapp_backends.terrain import build_terrain
from mujoco import batch as mj_batch

from lapp_cli.state import STATE_VARIABLES

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec

CONTACT_FORCE = 1.0  # N: a foot / the base touches the ground above this force
COLLISION_FORCE = 0.1  # N: a thigh / calf counts as a collision above this force
MAX_SPEED = 500.0  # m/s or rad/s: any qvel beyond is an exploded simulation
_BAD_WARNINGS = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                  mujoco.mjtWarning.mjWARN_BADQACC)]
_VEL = int(mujoco.mjtStage.mjSTAGE_VEL)
_NONE = int(mujoco.mjtStage.mjSTAGE_NONE)


def _norm3(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def resolve_robot(name: str) -> Robot:
    """``go2`` (or another file in backends/robots), or ``menagerie:<name>`` when that package is there."""
    if name.startswith("menagerie:"):
        from lapp_backends.mujoco.menagerie import load_menagerie_robot

        return load_menagerie_robot(name.partition(":")[2])
    return load_robot(name)


def default_pose(robot: Robot, groups: dict[str, float]) -> np.ndarray:
    """Default joint angles from the spec's groups (hip_left/right, thigh_front/rear, calf)."""
    out = []
    for joint in robot.joint_names:
        leg, part = joint[:2], joint.split("_")[1]
        if part == "hip":
            out.append(groups["hip_left"] if leg[1] == "L" else groups["hip_right"])
        elif part == "thigh":
            out.append(groups["thigh_front"] if leg[0] == "F" else groups["thigh_rear"])
        else:
            out.append(groups["calf"])
    return np.array(out)


class MujocoBackend:
    def __init__(self, sim: SimSpec, device: str = "cpu") -> None:
        if device != "cpu":
            raise ValueError("the MuJoCo backend fills CPU tensors; move them to the device above it")
        self.sim = sim
        self.robot = resolve_robot(sim.robot)
        self.terrain = build_terrain(sim.terrain, seed=sim.seed)
        self.model, self.layout = compile_model(self.robot, sim, self.terrain)
        self.num_envs = sim.num_envs
        self.num_actions = len(self.robot.joint_names)
        self.decimation = sim.decimation
        self.dt = sim.dt * sim.decimation
        self.max_episode_length = max(1, round(sim.episode_length_s / self.dt))
        self.nthread = sim.solver.nthread or available_cores()
        self.batch = mj_batch.Batch(self.model, self.num_envs, nthread=self.nthread, persistent=True)
        self._qpos = self.batch.bind("qpos")
        self._qvel = self.batch.bind("qvel")
        self._ctrl = self.batch.bind("ctrl")
        self._sensordata = self.batch.bind("sensordata")
        self._actuator_force = self.batch.bind("actuator_force")
        self._streams = EnvStreams(self.num_envs, sim.seed)
        self._setup_constants()
        self._setup_state()
        self.reset()

    # ------------------------------------------------------------------ setup
    def _setup_constants(self) -> None:
        robot, sim, lay = self.robot, self.sim, self.layout
        self.default_joint_pos = default_pose(robot, sim.init.default_joint_pos)
        joints = robot.actuated_joints
        self._joint_lo = np.array([j.range[0] for j in joints])  # type: ignore[index]
        self._joint_hi = np.array([j.range[1] for j in joints])  # type: ignore[index]
        mid, half = 0.5 * (self._joint_lo + self._joint_hi), 0.5 * (self._joint_hi - self._joint_lo)
        self._soft_lo = mid - sim.control.soft_joint_limit * half
        self._soft_hi = mid + sim.control.soft_joint_limit * half
        self._foot_radius = np.array([robot.foot_radius(f) for f in robot.feet])
        self._i_foot_pos = sensor_index(lay.foot_pos, 3)
        self._i_foot_vel = sensor_index(lay.foot_linvel, 3)
        self._i_foot_ang = sensor_index(lay.foot_angvel, 3)
        self._i_foot_force = sensor_index(lay.foot_contact, 4)[:, 1:]
        self._i_base_force = sensor_index(lay.base_contact, 4)[:, 1:]
        self._i_collision_force = sensor_index(lay.collision, 4)[:, 1:]
        # which penalised body (thighs, then calves) each collision sensor belongs to
        owners = list(range(len(robot.thighs)))
        owners += [len(robot.thighs) + i for i, c in enumerate(robot.calves) for _ in robot.non_foot_geoms(c)]
        self._collision_member = np.zeros((len(owners), len(robot.thighs) + len(robot.calves)), np.float32)
        self._collision_member[np.arange(len(owners)), owners] = 1.0
        self._resample_steps = max(1, round(sim.commands.resample_s / self.dt))
        push = sim.randomization.push_interval_s
        self._push_steps = max(1, round(push / self.dt)) if push else 0
        self._foot_geoms = np.array([self.model.geom(f).id for f in robot.feet])
        self._terrain_geoms = np.array([g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] == 0])
        self._body_mass0 = self.model.body_mass.copy()
        self._body_inertia0 = self.model.body_inertia.copy()
        self._base_body = self.model.body(robot.base).id

    def _setup_state(self) -> None:
        n = self.num_envs
        self._np: dict[str, np.ndarray] = {
            name: np.zeros((n, *var.shape), dtype=np.float32) for name, var in STATE_VARIABLES.items()}
        self.state: dict[str, torch.Tensor] = {k: torch.from_numpy(v) for k, v in self._np.items()}
        self.episode_step = np.zeros(n, dtype=np.int64)
        self._last_joint_vel = np.zeros((n, self.num_actions), dtype=np.float32)
        self._last_contact = np.zeros((n, 4), dtype=bool)
        self._warn_seen = np.zeros(n, dtype=np.int64)
        self._target = np.zeros((n, self.num_actions))

    # ------------------------------------------------------------------ protocol
    def reset(self, ids: torch.Tensor | np.ndarray | None = None) -> None:
        rows = self._rows(ids)
        if not len(rows):
            return
        self._randomize_model(rows)
        self.batch.reset(rows, stage=_NONE)  # state written before a reset would be discarded
        self._spawn(rows)
        self.batch.forward(rows)
        self._warn_seen[rows] = self._warning_counts()[rows]
        s = self._np
        self._read(rows)
        start_episodes(s, rows, self._last_joint_vel, self._last_contact)
        self.episode_step[rows] = 0
        self._sample_commands(rows)

    def step(self, actions: torch.Tensor) -> StepResult:
        s = self._np
        begin_step(s, actions, self.sim.control, self.default_joint_pos, self._target, self._last_joint_vel)
        self._ctrl[:] = self._target
        self._push()

        failed = self._advance()
        everyone = slice(None)
        self._read(everyone)
        failed |= self._exploded()
        self._bookkeep()
        return finish_step(s, failed, self.sim.termination, self.episode_step, self.max_episode_length,
                           self._resample_steps, self._sample_commands)

    def ground_height(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return ground_height_tensor(self.terrain, x, y)

    def close(self) -> None:
        self.batch = None  # type: ignore[assignment]

    # ------------------------------------------------------------------ physics
    def _advance(self) -> np.ndarray:
        """Step the batch; flag envs that MuJoCo rejected or auto-reset (bad qpos/qvel/qacc)."""
        failed = np.zeros(self.num_envs, dtype=bool)
        try:
            self.batch.step(nstep=self.decimation, stage=_VEL)
        except mj_batch.SimulationError as exc:
            failed[exc.ids] = True
        counts = self._warning_counts()
        failed |= counts > self._warn_seen
        self._warn_seen[:] = counts
        return failed

    def _warning_counts(self) -> np.ndarray:
        return self.batch.warning[:, _BAD_WARNINGS, 1].sum(axis=1)

    def _exploded(self) -> np.ndarray:
        qpos, qvel = self._qpos, self._qvel
        finite = np.isfinite(qpos).all(axis=1) & np.isfinite(qvel).all(axis=1)
        finite &= np.isfinite(self._sensordata).all(axis=1)
        with np.errstate(invalid="ignore"):
            calm = np.abs(qvel).max(axis=1) < MAX_SPEED
        return ~(finite & calm)

    def _push(self) -> None:
        if not self._push_steps:
            return
        due = np.flatnonzero((self.episode_step > 0) & (self.episode_step % self._push_steps == 0))
        if not len(due):
            return
        v = self.sim.randomization.push_vel
        self._qvel[due, 0:2] += self._streams.uniform(due, -v, v, 2)  # the batch steps from written state

    # ------------------------------------------------------------------ resets
    def _rows(self, ids: torch.Tensor | np.ndarray | None) -> np.ndarray:
        return env_rows(ids, self.num_envs)

    def _spawn(self, rows: np.ndarray) -> None:
        spawn = draw_spawn(self.sim, self.terrain, self._streams, rows, self.default_joint_pos,
                           self._joint_lo, self._joint_hi)
        qpos, qvel = self._qpos, self._qvel
        qpos[rows, 0:3] = spawn.pos
        qpos[rows, 3:7] = spawn.quat
        qpos[rows, 7:] = spawn.joints
        qvel[rows] = 0.0
        qvel[rows, 0:6] = spawn.base_vel
        self._ctrl[rows] = self.default_joint_pos

    def _randomize_model(self, rows: np.ndarray) -> None:
        rand, st = self.sim.randomization, self._streams
        if rand.friction is not None:
            mu = st.uniform(rows, *rand.friction, 1)
            friction = self.batch.expand("geom_friction")
            foot_mu = np.array([self.robot.geom(f).contact.friction[0] for f in self.robot.feet])
            friction[rows[:, None], self._foot_geoms[None, :], 0] = mu * foot_mu
            friction[rows[:, None], self._terrain_geoms[None, :], 0] = mu
        if rand.restitution is not None:
            e = st.uniform(rows, *rand.restitution, 1)
            foot = self.robot.foot_contact
            solref = self.batch.expand("geom_solref")
            solref[rows[:, None], self._foot_geoms[None, :]] = restitution_solref(e, foot.solref, foot.solimp)
        if rand.mass_scale is None and rand.added_mass is None:
            return
        scale = st.uniform(rows, *(rand.mass_scale or (1.0, 1.0)), 1)
        added = st.uniform(rows, *(rand.added_mass or (0.0, 0.0)), 1)[:, 0]
        mass = self.batch.expand("body_mass")
        inertia = self.batch.expand("body_inertia")
        mass[rows] = self._body_mass0 * scale
        inertia[rows] = self._body_inertia0 * scale[:, :, None]
        base = self._base_body
        scaled_base = mass[rows, base].copy()
        mass[rows, base] = scaled_base + added
        inertia[rows, base] *= ((scaled_base + added) / scaled_base)[:, None]  # same shape, heavier
        self.batch.set_const(rows)

    def _sample_commands(self, rows: np.ndarray) -> None:
        c = self.sim.commands
        cmd = self._np["command"]
        if not c.enabled:
            cmd[rows] = 0.0
            return
        lo = np.array([c.lin_vel_x[0], c.lin_vel_y[0], c.ang_vel_yaw[0]])
        hi = np.array([c.lin_vel_x[1], c.lin_vel_y[1], c.ang_vel_yaw[1]])
        cmd[rows] = self._streams.uniform(rows, lo, hi, 3)

    # ------------------------------------------------------------------ state
    def _read(self, rows: np.ndarray | slice) -> None:
        """Instantaneous entries of the state for ``rows`` from qpos, qvel and sensordata."""
        s = self._np
        qpos, qvel, sd = self._qpos[rows], self._qvel[rows], self._sensordata[rows]
        quat, lin_w, ang_b = qpos[:, 3:7], qvel[:, 0:3], qvel[:, 3:6]  # free joint: world lin, body ang
        s["base_pos"][rows] = qpos[:, 0:3]
        s["base_lin_vel_world"][rows] = lin_w
        s["base_lin_vel"][rows] = rotate_inverse(quat, lin_w)
        s["base_ang_vel"][rows] = ang_b
        s["base_ang_vel_world"][rows] = rotate(quat, ang_b)
        s["projected_gravity"][rows] = gravity_in_body(quat)
        s["base_rpy"][rows] = rpy(quat)
        ground = self.terrain.height(qpos[:, 0], qpos[:, 1])
        s["ground_height"][rows, 0] = ground
        s["base_height"][rows, 0] = qpos[:, 2] - ground

        foot_pos, foot_vel, foot_ang = sd[:, self._i_foot_pos], sd[:, self._i_foot_vel], sd[:, self._i_foot_ang]
        force = -sd[:, self._i_foot_force]  # the sensor reports the foot's push on the ground
        contact = _norm3(force) > CONTACT_FORCE
        s["feet_contact_forces"][rows] = force
        s["feet_contacts"][rows] = contact
        r = self._foot_radius
        bottom = foot_pos[:, :, 2] - r
        s["feet_heights"][rows] = bottom - self.terrain.height(foot_pos[:, :, 0], foot_pos[:, :, 1])
        # velocity of the sphere's lowest point: v + w x (0, 0, -r)
        slip_x = foot_vel[:, :, 0] - r * foot_ang[:, :, 1]
        slip_y = foot_vel[:, :, 1] + r * foot_ang[:, :, 0]
        s["feet_slip_speed"][rows] = np.hypot(slip_x, slip_y) * contact

        q, qd = qpos[:, 7:], qvel[:, 6:]
        s["joint_pos"][rows] = q
        s["joint_vel"][rows] = qd
        s["joint_pos_rel"][rows] = q - self.default_joint_pos
        s["joint_limit_violation"][rows] = (np.maximum(self._soft_lo - q, 0.0)
                                            + np.maximum(q - self._soft_hi, 0.0))
        s["torques"][rows] = self._actuator_force[rows]
        s["base_contact"][rows, 0] = (_norm3(sd[:, self._i_base_force]) > CONTACT_FORCE).any(axis=1)
        hit = _norm3(sd[:, self._i_collision_force]) > COLLISION_FORCE
        s["collisions"][rows, 0] = ((hit.astype(np.float32) @ self._collision_member) > 0).sum(axis=1)

    def _bookkeep(self) -> None:
        """Entries that depend on the previous policy step (all envs)."""
        s, dt = self._np, self.dt
        update_previous_step_entries(s, self._last_joint_vel, self._last_contact, dt)
        self.episode_step += 1
        s["time"][:, 0] = self.episode_step * dt

    def __repr__(self) -> str:
        return (f"MujocoBackend(robot={self.robot.name!r}, terrain={self.terrain.kind!r}, "
                f"num_envs={self.num_envs}, nthread={self.nthread})")

    def render(self, renderer: Any, env: int = 0, camera: Any = -1, decorate: Any = None) -> np.ndarray:
        """RGB frame (H, W, 3) uint8 of simulation ``env`` through a caller-owned ``mujoco.Renderer``.

        ``camera`` is what ``Renderer.update_scene`` takes; ``decorate(scene, data)`` may add or recolour
        scene geoms before drawing.  The persistent batch keeps each env's positions current, so the
        env's MjData copy is drawable as it is.
        """
        if getattr(self, "_render_data", None) is None:
            self._render_data = mujoco.MjData(self.model)
        data = self.batch.get_data(int(env), self._render_data)
        renderer.update_scene(data, camera)
        if decorate is not None:
            decorate(renderer.scene, data)
        return renderer.render()

    def info(self) -> dict[str, Any]:
        """What a benchmark or a run log wants to know about this simulation."""
        o = self.model.opt
        return {"robot": self.robot.name, "terrain": self.terrain.kind, "num_envs": self.num_envs,
                "nthread": self.nthread, "dt": float(o.timestep), "decimation": self.decimation,
                "cone": "elliptic" if o.cone == mujoco.mjtCone.mjCONE_ELLIPTIC else "pyramidal",
                "impratio": float(o.impratio), "iterations": int(o.iterations)}
