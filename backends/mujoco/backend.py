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

from collections.abc import Collection
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import torch
from lapp_backends.base import StepResult
from lapp_backends.common import MAX_SPEED, BackendCore, RawReadout, like
from lapp_backends.mujoco.model import compile_model, restitution_solref, sensor_index
from lapp_backends.robots import resolve_robot
from lapp_backends.rotations import namespace, rotate
from mujoco import batch as mj_batch

from lapp_cli.io import available_cores

if TYPE_CHECKING:
    from lapp_cli.spec.errors import SpecProblem
    from lapp_cli.spec.models import SimSpec

_BAD_WARNINGS = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                  mujoco.mjtWarning.mjWARN_BADQACC)]
_VEL = int(mujoco.mjtStage.mjSTAGE_VEL)
_NONE = int(mujoco.mjtStage.mjSTAGE_NONE)


class MujocoBackend(BackendCore):
    """The legged family's MuJoCo backend; a robot given as an MJCF file gets ``ArticulatedBackend`` instead, one
    of packaged parts (the Shadow Hands) ``PartsBackend``."""

    def __new__(cls, sim: SimSpec, device: str = "cpu", reads: Collection[str] | None = None) -> MujocoBackend:
        robot = resolve_robot(sim.robot) if cls is MujocoBackend else None
        if robot is not None and robot.parts:
            from lapp_backends.mujoco.parts import PartsBackend  # why: it subclasses this class (a cycle)

            return super().__new__(PartsBackend)
        if robot is not None and robot.mjcf is not None:
            from lapp_backends.mujoco.articulated import ArticulatedBackend  # why: it subclasses this class

            return super().__new__(ArticulatedBackend)
        return super().__new__(cls)

    label = "MuJoCo"  # in the CPU-tensor error

    @classmethod
    def check_supported(cls, sim: SimSpec) -> list[SpecProblem]:
        """Nothing: MuJoCo builds every robot, terrain and scene lapp describes."""
        return []


    def __init__(self, sim: SimSpec, device: str = "cpu", reads: Collection[str] | None = None) -> None:
        self._require_cpu(device, self.label)
        self._setup_core(sim, resolve_robot(sim.robot), reads)
        self.model = self._compile()
        self._load()
        self._setup_constants()
        self._setup_state()
        self.reset()

    # index arrays into the simulator's arrays that a device-filled subclass moves to its device
    index_arrays: tuple[str, ...] = ("_i_foot_pos", "_i_foot_vel", "_i_foot_ang", "_i_foot_force", "_i_base_force",
                                     "_i_collision_force", "_collision_member")

    def _load(self) -> None:
        """The stepper of the compiled model and the host arrays the readout reads (``_qpos`` ...)."""
        self.nthread = self.sim.solver.nthread or available_cores()
        self.batch = mj_batch.Batch(self.model, self.num_envs, nthread=self.nthread, persistent=True)
        self._bind_state_arrays()

    def _bind_state_arrays(self) -> None:
        for name in ("qpos", "qvel", "ctrl", "sensordata", "actuator_force"):
            setattr(self, f"_{name}", self._array(name))

    def _array(self, name: str) -> Any:
        """The simulator's per-env array ``name`` (n, ...), written and read in place."""
        return self.batch.bind(name)

    # ------------------------------------------------------------------ setup
    def _compile(self) -> mujoco.MjModel:
        model, self.layout = compile_model(self.robot, self.sim, self.terrain)
        return model

    def _setup_constants(self) -> None:
        robot, lay = self.robot, self.layout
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
        self._foot_geoms = np.array([self.model.geom(f).id for f in robot.feet])
        self._terrain_geoms = np.array([g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] == 0])
        self._body_mass0 = self.model.body_mass.copy()
        self._body_inertia0 = self.model.body_inertia.copy()
        self._base_body = self.model.body(robot.base).id

    def _setup_state(self) -> None:
        super()._setup_state()
        n = self.num_envs
        self._warn_seen = np.zeros(n, dtype=np.int64)
        self._target = self._ctrl  # the position actuators' targets: the step writes them in place

    # ------------------------------------------------------------------ protocol
    def reset(self, ids: torch.Tensor | np.ndarray | None = None) -> None:
        rows = self._rows(ids)
        if not len(rows):
            return
        self._randomize_model(rows)
        self._clear(rows)
        self._spawn(rows)
        self._settle(rows)
        self._read(rows)
        self._start_episodes(rows)

    def _clear(self, rows: np.ndarray) -> None:
        """Fresh simulator state for ``rows``, before the spawn is written."""
        self.batch.reset(rows, stage=_NONE)  # state written before a reset would be discarded

    def _settle(self, rows: np.ndarray) -> None:
        """The derived quantities of the spawned ``rows`` (positions, sensors), and their warning counts."""
        self.batch.forward(rows)
        self._warn_seen[rows] = self._warning_counts()[rows]

    def step(self, actions: torch.Tensor) -> StepResult:
        self._begin_step(actions)
        self._push()

        failed = self._advance()
        everyone = slice(None)
        self._read(everyone)
        failed |= self._exploded()
        return self._finish_step(failed)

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

    def _exploded(self) -> Any:
        """Envs with a non-finite state or a speed no simulation reaches (numpy, or torch for a device)."""
        qpos, qvel, xp = self._qpos, self._qvel, namespace(self._qpos)
        finite = xp.all(xp.isfinite(qpos), axis=1) & xp.all(xp.isfinite(qvel), axis=1)
        finite &= xp.all(xp.isfinite(self._sensordata), axis=1)
        with np.errstate(invalid="ignore"):
            calm = xp.max(xp.abs(qvel), axis=1) < MAX_SPEED
        return ~(finite & calm)

    def _push(self) -> None:
        kicks = self._push_kicks()
        if kicks is not None:
            due, kick = kicks
            self._qvel[due, 0:2] += like(self._qvel, kick)  # the simulator steps from written state

    # ------------------------------------------------------------------ resets
    def _spawn(self, rows: np.ndarray) -> None:
        spawn = self._draw_spawn(rows)
        qpos, qvel = self._qpos, self._qvel
        qpos[rows, 0:3] = like(qpos, spawn.pos)
        qpos[rows, 3:7] = like(qpos, spawn.quat)
        qpos[rows, 7:] = like(qpos, spawn.joints)
        qvel[rows] = 0.0
        qvel[rows, 0:6] = like(qvel, spawn.base_vel)
        self._ctrl[rows] = like(self._ctrl, self.default_joint_pos)

    def _randomize_model(self, rows: np.ndarray) -> None:
        rand, st = self.sim.randomization, self._streams
        if rand.friction is not None:
            mu = st.uniform(rows, *rand.friction, 1)
            friction = self._per_env("geom_friction")
            foot_mu = np.array([self.robot.geom(f).contact.friction[0] for f in self.robot.feet])
            friction[rows[:, None], self._foot_geoms[None, :], 0] = mu * foot_mu
            friction[rows[:, None], self._terrain_geoms[None, :], 0] = mu
        if rand.restitution is not None:
            e = st.uniform(rows, *rand.restitution, 1)
            foot = self.robot.foot_contact
            solref = self._per_env("geom_solref")
            solref[rows[:, None], self._foot_geoms[None, :]] = restitution_solref(e, foot.solref, foot.solimp)
        masses = rand.mass_scale is not None or rand.added_mass is not None
        if masses:
            scale = st.uniform(rows, *(rand.mass_scale or (1.0, 1.0)), 1)
            added = st.uniform(rows, *(rand.added_mass or (0.0, 0.0)), 1)[:, 0]
            mass = self._per_env("body_mass")
            inertia = self._per_env("body_inertia")
            mass[rows] = self._body_mass0 * scale
            inertia[rows] = self._body_inertia0 * scale[:, :, None]
            base = self._base_body
            scaled_base = mass[rows, base].copy()
            mass[rows, base] = scaled_base + added
            inertia[rows, base] *= ((scaled_base + added) / scaled_base)[:, None]  # same shape, heavier
        if masses or rand.friction is not None or rand.restitution is not None:
            self._model_changed(rows, masses)

    def _per_env(self, field: str) -> np.ndarray:
        """A model field with one row per env (n, ...), written in place by the randomisation."""
        return self.batch.expand(field)

    def _model_changed(self, rows: np.ndarray, masses: bool) -> None:
        """After ``_per_env`` fields were written for ``rows``: recompute what masses derive (``set_const``)."""
        if masses:
            self.batch.set_const(rows)

    # ------------------------------------------------------------------ state
    def _read(self, rows: np.ndarray | slice) -> None:
        """Instantaneous entries of the state for ``rows`` from qpos, qvel and sensordata."""
        qpos, qvel, sd = self._qpos[rows], self._qvel[rows], self._sensordata[rows]
        quat, ang_b = qpos[:, 3:7], qvel[:, 3:6]  # free joint: world linear, body angular velocity
        self._fill(rows, RawReadout(
            base_pos=qpos[:, 0:3], base_quat=quat, lin_vel_world=qvel[:, 0:3], ang_vel_body=ang_b,
            ang_vel_world=rotate(quat, ang_b), foot_pos=sd[:, self._i_foot_pos], foot_vel=sd[:, self._i_foot_vel],
            foot_ang=sd[:, self._i_foot_ang],
            foot_force=-sd[:, self._i_foot_force],  # the sensor reports the foot's push on the ground
            q=qpos[:, 7:], qd=qvel[:, 6:], torques=self._actuator_force[rows], base_forces=sd[:, self._i_base_force],
            collision_forces=sd[:, self._i_collision_force], collision_member=self._collision_member))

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
