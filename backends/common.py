"""What every backend shares, so the named state means the same thing on each simulator.

* ``BackendCore``: the constants, the named state (allocated from the robot family's schema), commands,
  pushes and the named-state fills: the legged family's from a ``RawReadout``, the articulated family's
  (any fixed-base robot) from a ``JointReadout`` by each entry's declared ``source``.  The legged fill takes
  numpy arrays or torch tensors alike: the CPU simulators' host arrays, which ``state`` wraps without copies,
  or a device backend's tensors (``fills_on_device``: warp), filled into ``state`` on that device.
* The bookkeeping (episode history, touch-downs, terminations, time-outs) is torch on the backend's
  ``device``, working on ``state`` in place; each history entry is kept where the family has it.
* Spawns are drawn in numpy from the per-env random streams, the same draws on every backend.
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from lapp_backends.base import StepResult
from lapp_backends.robots import default_joint_angles
from lapp_backends.rotations import flip_rpy, from_pitch, gravity_in_body, namespace, rotate, rotate_inverse, rpy
from lapp_backends.streams import EnvStreams
from lapp_backends.terrain import build_terrain

from lapp_cli.spec.models import TERMINATION_READS
from lapp_cli.state import schema_for

if TYPE_CHECKING:
    from lapp_backends.robots import Robot
    from lapp_backends.streams import EnvStreams
    from lapp_backends.terrain import Terrain
    from torch import Tensor

    from lapp_cli.spec.models import ControlSpec, SimSpec, TerminationSpec


def update_feet_air(state: dict[str, Tensor], last_contact: Tensor, dt: float) -> None:
    """Touch-downs and air times from this policy step's foot contacts (in place; updates ``last_contact``).

    Contact is filtered over two steps (in contact now or on the previous step), so a one-step dropout of a
    loaded foot's contact is not a flight: without it, contact flicker counts as many very short flights,
    which the air-time reward punishes as if the robot were tapping its feet.
    """
    contact = state["feet_contacts"] > 0
    filtered = contact | last_contact
    air = state["feet_air_time"]
    touchdown = filtered & (air > 0)  # in the air at the end of the previous step, touching now
    air += dt
    state["feet_touchdown"].copy_(touchdown)
    state["feet_last_air_time"].copy_(torch.where(touchdown, air, state["feet_last_air_time"]))
    air.masked_fill_(filtered, 0.0)
    last_contact.copy_(contact)


@dataclass
class StepHistory:
    """What the bookkeeping keeps of the previous step beside the named state, per env."""

    last_joint_vel: Tensor  # (n, joints)
    last_contact: Tensor  # (n, feet) bool
    landed: Tensor  # (n,) bool: a foot has touched the ground since the episode began

    @classmethod
    def zeros(cls, n: int, joints: int, feet: int, device: Any = "cpu") -> StepHistory:
        return cls(torch.zeros((n, joints), dtype=torch.float32, device=device),
                   torch.zeros((n, feet), dtype=torch.bool, device=device),
                   torch.zeros(n, dtype=torch.bool, device=device))


def update_previous_step_entries(state: dict[str, Tensor], history: StepHistory, dt: float) -> None:
    """joint_acc, touch-downs / air times and base_height_max: the entries that need the previous step."""
    if "joint_acc" in state:
        torch.sub(state["joint_vel"], history.last_joint_vel, out=state["joint_acc"])
        state["joint_acc"].div_(dt)
    if "feet_air_time" in state:  # with feet_contacts, feet_touchdown and feet_last_air_time (the family's needs)
        update_feet_air(state, history.last_contact, dt)
    if "feet_contacts" in state:
        history.landed |= (state["feet_contacts"] > 0).any(dim=1)
    if "base_height_max" in state:
        # The drop from the spawn height (0.42 m over a 0.3 m stance; up to 1 m in the air starts) is not a
        # jump: the running maximum starts at the landing and is 0 before it.
        peak = torch.maximum(state["base_height_max"], state["base_height"])
        state["base_height_max"].copy_(torch.where(history.landed[:, None], peak, 0.0))
    if "base_pitch_unwrapped" in state:  # the step's turn about the lateral axis: no angle jumps in a roll
        state["base_pitch_unwrapped"][:, 0] += lateral_turn(state["last_projected_gravity"],
                                                            state["projected_gravity"], state["base_ang_vel"], dt)


def pitch_angle(gravity: Tensor) -> Tensor:
    """Pitch about the body y axis in (-pi, pi] from projected gravity (sin p, ., -cos p); unlike the ZYX Euler
    pitch it runs on through 90 degrees, as a flip does."""
    return torch.atan2(gravity[:, 0], -gravity[:, 2])


def lateral_turn(last_gravity: Tensor, gravity: Tensor, ang_vel: Tensor, dt: float) -> Tensor:
    """The body's turn about its lateral (y) axis over one policy step, rad (positive nose down).

    Gravity seen from the body turns against the body, so the shortest turn taking ``last_gravity`` to
    ``gravity`` is the body's turn about every axis across gravity: exact for a flip at any heading.  Its
    turn about the vertical, which gravity cannot see, comes from the body rate ``ang_vel``; it has a share
    on the lateral axis only while that axis is tilted.  A roll or a yaw adds ~0, where the change of
    ``pitch_angle`` jumps by pi each time a roll stands the lateral axis upright.
    """
    axis = torch.linalg.cross(last_gravity, gravity, dim=1)
    sin = axis.norm(dim=1)
    angle = torch.atan2(sin, (last_gravity * gravity).sum(dim=1))
    across = -axis[:, 1] * angle / sin.clamp(min=1e-12)  # the body turns the opposite way to gravity
    vertical = (ang_vel * gravity).sum(dim=1) * dt * gravity[:, 1]
    return across + vertical


def terminated(termination: TerminationSpec, state: dict[str, Tensor]) -> Tensor:
    """Bool (num_envs,): the task's termination conditions on the named state; a condition applies where
    the robot's family has the entry it reads (the task loader rejects one set where it has not)."""
    out = torch.zeros_like(state["actions"][:, 0], dtype=torch.bool)
    have = {name for name, needs in TERMINATION_READS.items() if needs in state}
    if termination.base_contact and "base_contact" in have:
        out |= state["base_contact"][:, 0] > 0
    if termination.max_roll is not None and "max_roll" in have:
        out |= state["base_rpy"][:, 0].abs() > termination.max_roll
    if termination.max_pitch is not None and "max_pitch" in have:
        out |= state["base_rpy"][:, 1].abs() > termination.max_pitch
    if termination.min_base_height is not None and "min_base_height" in have:
        out |= state["base_height"][:, 0] < termination.min_base_height
    if termination.min_object_height is not None and "min_object_height" in have:
        out |= state["object_pos"][:, 2] < termination.min_object_height
    return out


SPAWN_JITTER = 0.5  # m: half-width of the random xy offset around the tile centre


def env_rows(ids: Any, num_envs: int) -> np.ndarray:
    """Sorted unique env indices (int32) from None (all), a bool mask, or ids (torch or numpy)."""
    if ids is None:
        return np.arange(num_envs, dtype=np.int32)
    arr = ids.detach().cpu().numpy() if hasattr(ids, "detach") else np.asarray(ids)
    if arr.dtype == bool:
        arr = np.flatnonzero(arr)
    return np.unique(arr.astype(np.int64)).astype(np.int32)


@dataclass
class Spawn:
    """Fresh-episode poses, drawn the same way on every backend (same seed, same robots)."""

    pos: np.ndarray  # (n, 3) base position, world
    quat: np.ndarray  # (n, 4) base orientation, w x y z
    joints: np.ndarray  # (n, 12) joint angles
    base_vel: np.ndarray  # (n, 6) free-joint velocity: world linear, body angular


def draw_spawn(sim: SimSpec, terrain: Terrain, streams: EnvStreams, rows: np.ndarray, default_pose: np.ndarray,
               joint_lo: np.ndarray, joint_hi: np.ndarray) -> Spawn:
    init, rand, st = sim.init, sim.randomization, streams
    n = len(rows)
    origin = terrain.origins[rows % terrain.num_tiles]
    xy = origin + st.uniform(rows, -SPAWN_JITTER, SPAWN_JITTER, 2)
    ground = terrain.height(xy[:, 0], xy[:, 1])
    height = np.full(n, init.base_height)
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    if rand.air_start_fraction > 0:  # jump / backflip warm-up: some episodes start in the air
        u = st.uniform(rows, 0.0, 1.0, 3)
        air = u[:, 0] < rand.air_start_fraction
        lo, hi = rand.air_start_height
        height = np.where(air, lo + (hi - lo) * u[:, 1], height)
        lo, hi = rand.air_start_pitch
        quat = np.where(air[:, None], from_pitch(lo + (hi - lo) * u[:, 2]), quat)
    joints = draw_joints(sim, streams, rows, default_pose, joint_lo, joint_hi)
    base_vel = np.zeros((n, 6))
    if init.base_vel > 0:
        base_vel = st.uniform(rows, -init.base_vel, init.base_vel, 6)
    return Spawn(np.column_stack([xy, ground + height]), quat, joints, base_vel)


def draw_joints(sim: SimSpec, streams: EnvStreams, rows: np.ndarray, default_pose: np.ndarray,
                joint_lo: np.ndarray, joint_hi: np.ndarray) -> np.ndarray:
    """Fresh-episode joint angles (n, joints): the default pose times U(joint_pos_scale), inside the limits."""
    lo, hi = sim.init.joint_pos_scale
    return np.clip(default_pose * streams.uniform(rows, lo, hi, len(default_pose)), joint_lo, joint_hi)


def start_episodes(state: dict[str, Tensor], rows: Tensor, history: StepHistory) -> None:
    """Clear the history entries of freshly reset envs (after their state was read); ``rows`` on the device."""
    for name in ("actions", "last_actions", "joint_acc", "feet_air_time", "feet_last_air_time",
                 "feet_touchdown", "time"):
        if name in state:
            state[name][rows] = 0.0
    if "base_height_max" in state:
        state["base_height_max"][rows] = 0.0  # until a foot touches the ground
    if "base_pitch_unwrapped" in state:  # before the previous-step copies: one of them is of it
        state["base_pitch_unwrapped"][rows, 0] = pitch_angle(state["projected_gravity"][rows])
    for name, source in PREVIOUS_STEP.items():
        if name in state:
            state[name][rows] = state[source][rows]
    if "joint_vel" in state:
        history.last_joint_vel[rows] = state["joint_vel"][rows]
    if "feet_contacts" in state:
        history.last_contact[rows] = state["feet_contacts"][rows] > 0
    history.landed[rows] = False


PREVIOUS_STEP = {"last_base_rpy": "base_rpy", "last_projected_gravity": "projected_gravity",  # entry: source
                 "last_base_pitch_unwrapped": "base_pitch_unwrapped"}


def begin_step(state: dict[str, Tensor], actions: Tensor, control: ControlSpec, last_joint_vel: Tensor) -> None:
    """Store this step's actions (clipped) and keep the previous step's entries."""
    a = torch.as_tensor(actions).to(device=state["actions"].device, dtype=torch.float32)
    if "last_actions" in state:
        state["last_actions"].copy_(state["actions"])
    torch.clamp(a, -control.clip_actions, control.clip_actions, out=state["actions"])
    for name, source in PREVIOUS_STEP.items():
        if name in state:
            state[name].copy_(state[source])
    if "joint_vel" in state:
        last_joint_vel.copy_(state["joint_vel"])


def finish_step(state: dict[str, Tensor], failed: Tensor, termination: TerminationSpec, episode_step: Tensor,
                max_episode_length: int, resample_steps: int, sample_commands: Callable[[Tensor], None],
                on_device: bool = False) -> StepResult:
    """Terminations, time-outs and command resampling at the end of a policy step; invalid physics
    (``failed``) terminates those envs and is zeroed so rewards and observations stay finite until reset.
    ``nan_resets`` is an int, or a 0-d tensor for a state filled ``on_device``."""
    # on the host the count is free and most steps need no zeroing; on a device, asking would wait for it
    nan_resets: int | Tensor = failed.sum() if on_device else int(failed.sum())
    if on_device or nan_resets:
        for tensor in state.values():
            tensor.nan_to_num_(nan=0.0, posinf=0.0, neginf=0.0)
    ended = terminated(termination, state) | failed
    time_outs = (episode_step >= max_episode_length) & ~ended
    due = torch.nonzero((episode_step % resample_steps == 0) & ~ended & ~time_outs)[:, 0]
    if len(due):
        sample_commands(due)
    return StepResult(terminated=ended, time_outs=time_outs, info={"nan_resets": nan_resets})


def ground_height_tensor(terrain: Terrain, x: Any, y: Any) -> Any:
    """``Terrain.height`` for torch tensors (the Backend protocol's ``ground_height``): float32 on ``x``'s
    device, computed there in ``x``'s precision."""
    return terrain.height(x.detach(), y.detach()).to(torch.float32)


MAX_SPEED = 500.0  # m/s or rad/s: any velocity beyond is an exploded simulation


def norm3(v: Any) -> Any:
    """Euclidean norms over the last axis (numpy or torch)."""
    if isinstance(v, np.ndarray):
        return np.sqrt(np.einsum("...i,...i->...", v, v))
    return torch.linalg.vector_norm(v, dim=-1)


def like(reference: Any, value: Any) -> Any:
    """``value`` (numpy or a number) as an array of ``reference``'s kind: itself for numpy, a tensor of the
    reference's dtype on its device for torch (what host-drawn spawns and kicks need on a device)."""
    if isinstance(reference, np.ndarray):
        return value
    return torch.as_tensor(value, dtype=reference.dtype, device=reference.device)


def store(target: Any, rows: Any, value: Any) -> None:
    """``target[rows] = value``: numpy casts on assignment, a tensor is cast to the target's dtype first."""
    target[rows] = value if isinstance(value, np.ndarray) else value.to(target.dtype)


@dataclass(frozen=True)
class FillConstants:
    """The per-joint and per-foot constants of the fills, in one array kind, dtype and device."""

    default_joint_pos: Any
    soft_lo: Any
    soft_hi: Any
    foot_radius: Any


def default_pose(robot: Robot, overrides: dict[str, float]) -> np.ndarray:
    """Default joint angles in action order: the robot's, with the spec's group or joint overrides."""
    pose = default_joint_angles(robot, overrides)
    return np.array([pose[j] for j in robot.joint_names])


@dataclass
class RawReadout:
    """What a backend reads from its simulator for some envs, in the named state's frames and units.

    Positions are world, base orientation is w x y z, forces are those on the robot (n, k, 3)."""

    base_pos: np.ndarray  # (n, 3) base link origin
    base_quat: np.ndarray  # (n, 4)
    lin_vel_world: np.ndarray  # (n, 3) base origin velocity
    ang_vel_body: np.ndarray  # (n, 3)
    ang_vel_world: np.ndarray  # (n, 3)
    foot_pos: np.ndarray  # (n, feet, 3) sphere centres
    foot_vel: np.ndarray  # (n, feet, 3)
    foot_ang: np.ndarray  # (n, feet, 3)
    foot_force: np.ndarray  # (n, feet, 3)
    q: np.ndarray  # (n, joints)
    qd: np.ndarray  # (n, joints)
    torques: np.ndarray  # (n, joints)
    base_forces: np.ndarray  # (n, k, 3): any of them above sim.contact.body_force is a base contact
    collision_forces: np.ndarray  # (n, m, 3): penalised-body contacts, above sim.contact.collision_force
    collision_member: np.ndarray | None = None  # (m, bodies): which body each force belongs to (None: its own)


@dataclass
class JointReadout:
    """What a backend reads for a robot of the articulated fill (a fixed base): joints, the points its
    entries name and its free objects."""

    q: np.ndarray  # (n, joints)
    qd: np.ndarray  # (n, joints)
    torques: np.ndarray  # (n, joints)
    sites: dict[str, np.ndarray]  # site name -> (n, 3) world position
    entities: dict[str, np.ndarray]  # entity name -> (n, 3) world position
    bodies: dict[str, np.ndarray] = field(default_factory=dict)  # body name -> (n, 3) world position
    free: dict[str, np.ndarray] = field(default_factory=dict)  # free body -> (n, 13): pos, quat, world linear
    # velocity, body angular velocity (a free joint's qpos and qvel)

    def point(self, name: str) -> np.ndarray:
        """World position (n, 3) of an entity, a site or a body, by name."""
        for table in (self.entities, self.sites, self.bodies):
            if name in table:
                return table[name]
        raise KeyError(name)

    def points(self, names: str) -> np.ndarray:
        """(n, k, 3) of the comma-separated ``names``."""
        points = [self.point(n) for n in names.split(",")]
        return namespace(points[0]).stack(points, axis=1)


def object_entry(source: str, target: str, raw: JointReadout) -> np.ndarray:
    """An articulated-fill entry that reads points or free bodies (see ``lapp_cli.state.SOURCES``)."""
    if source in ("site_pos", "entity_pos", "position"):
        return raw.points(target)
    if source == "site_to_entity":  # target = "site>entity": the vector from the site to the entity
        site, _, entity = target.partition(">")
        return raw.entities[entity] - raw.sites[site]
    if source == "distance":  # target = "a,b>c"
        starts, _, end = target.partition(">")
        return norm3(raw.points(starts) - raw.point(end)[:, None, :])
    free = raw.free[target]
    quat = free[:, 3:7]
    return {"body_quat": lambda: quat, "body_rpy": lambda: rpy(quat), "body_lin_vel": lambda: free[:, 7:10],
            "body_ang_vel": lambda: rotate(quat, free[:, 10:13])}[source]()


class BackendCore:
    """What every backend does the same way: constants, named state, commands, pushes, bookkeeping, fills.

    A subclass calls ``_require_cpu`` and ``_setup_core`` in its constructor, then ``_setup_state``; reads its
    simulator into a ``RawReadout`` (legged family) or a ``JointReadout`` (articulated) and calls ``_fill``
    or ``_fill_joints``; applies the kicks ``_push_kicks`` draws.
    """

    device = "cpu"  # the CPU backends' named state: float32 tensors wrapping the numpy arrays (no copies)
    fills_on_device = False  # True: the readout is torch on ``device`` and the fill writes ``state`` there
    num_envs: int
    num_actions: int
    dt: float
    state: dict[str, Any]

    @staticmethod
    def _require_cpu(device: str, label: str) -> None:
        if device != "cpu":
            raise ValueError(f"the {label} backend fills CPU tensors; move them to the device above it")

    def _setup_core(self, sim: SimSpec, robot: Robot, reads: Collection[str] | None = None) -> None:
        """``reads``: the entries the task reads (None: all); the state holds those and what they need."""
        self.sim, self.robot = sim, robot
        self.family = schema_for(sim.robot)
        self._kept = self.family.closure(reads)
        self._reads_all = reads is None  # a backend may then drop entries its scene cannot fill
        self.terrain = build_terrain(sim.terrain, seed=sim.seed)
        self.num_envs = sim.num_envs
        self.num_actions = len(robot.joint_names)
        self.decimation = sim.decimation
        self.dt = sim.dt * sim.decimation
        self.max_episode_length = max(1, round(sim.episode_length_s / self.dt))
        self._streams = EnvStreams(self.num_envs, sim.seed)
        self.default_joint_pos = default_pose(robot, sim.init.default_joint_pos)
        joints = robot.actuated_joints
        self._joint_lo = np.array([j.range[0] for j in joints])  # type: ignore[index]
        self._joint_hi = np.array([j.range[1] for j in joints])  # type: ignore[index]
        mid, half = 0.5 * (self._joint_lo + self._joint_hi), 0.5 * (self._joint_hi - self._joint_lo)
        self._soft_lo = mid - sim.control.soft_joint_limit * half
        self._soft_hi = mid + sim.control.soft_joint_limit * half
        self._foot_radius = np.array([robot.foot_radius(f) for f in robot.feet])
        self._entity_range = {name: self._range(name, e.low, e.high) for name, e in self.family.entities.items()}
        self._resample_steps = max(1, round(sim.commands.resample_s / self.dt))
        push = sim.randomization.push_interval_s
        self._push_steps = max(1, round(push / self.dt)) if push else 0

    def _setup_state(self) -> None:
        """The named state as numpy arrays the simulator readout fills (``_np``) and the torch tensors on
        ``device`` that share their memory (``state``); the bookkeeping works on the tensors."""
        n, dev = self.num_envs, self.device
        if self.fills_on_device:
            self.state = {name: torch.zeros((n, *self.family[name].shape), dtype=torch.float32, device=dev)
                          for name in self._kept}
            self._fill_target: dict[str, Any] = self.state
        else:
            self._np: dict[str, np.ndarray] = {
                name: np.zeros((n, *self.family[name].shape), dtype=np.float32) for name in self._kept}
            self.state = {k: torch.from_numpy(v) for k, v in self._np.items()}
            self._fill_target = self._np
        self._host_constants = FillConstants(self.default_joint_pos, self._soft_lo, self._soft_hi, self._foot_radius)
        self._device_constants: dict[tuple[Any, Any], FillConstants] = {}
        self.episode_step = torch.zeros(n, dtype=torch.int64, device=dev)
        self._history = StepHistory.zeros(n, self.num_actions, len(self.robot.feet), dev)

    # ------------------------------------------------------------------ protocol helpers
    def ground_height(self, x: Any, y: Any) -> Any:
        return ground_height_tensor(self.terrain, x, y)

    def _rows(self, ids: Any) -> np.ndarray:
        return env_rows(ids, self.num_envs)

    def _fill_rows(self, rows: np.ndarray | slice) -> Any:
        """``rows`` as an index of the arrays the fill writes: numpy rows become a tensor on the device for a
        device fill (CUDA takes no host index beside a device one)."""
        if self.fills_on_device and isinstance(rows, np.ndarray):
            return torch.from_numpy(rows.astype(np.int64)).to(self.device)
        return rows

    def _begin_step(self, actions: Any) -> None:
        """Store the actions and the previous step's entries; write the PD targets (float64, the simulator's)."""
        c = self.sim.control
        begin_step(self.state, actions, c, self._history.last_joint_vel)
        a = self._fill_target["actions"]
        self._target[:] = a * c.action_scale + self._constants(a).default_joint_pos

    def _finish_step(self, failed: np.ndarray | Tensor) -> StepResult:
        """Bookkeeping of the previous-step entries, then terminations, time-outs and command resampling."""
        s, dt = self.state, self.dt
        update_previous_step_entries(s, self._history, dt)
        self.episode_step += 1
        if "time" in s:
            s["time"][:, 0] = self.episode_step.double() * dt
        failed_rows = failed if isinstance(failed, torch.Tensor) else torch.from_numpy(failed).to(self.device)
        return finish_step(s, failed_rows, self.sim.termination, self.episode_step, self.max_episode_length,
                           self._resample_steps, self._sample_commands, on_device=self.fills_on_device)

    def _start_episodes(self, rows: np.ndarray) -> None:
        """After the fresh episodes' state was read: clear their history, draw their commands."""
        idx = torch.from_numpy(rows.astype(np.int64)).to(self.device)
        start_episodes(self.state, idx, self._history)
        self.episode_step[idx] = 0
        self._sample_commands(idx)

    def _draw_joints(self, rows: np.ndarray) -> np.ndarray:
        return draw_joints(self.sim, self._streams, rows, self.default_joint_pos, self._joint_lo, self._joint_hi)

    def _draw_spawn(self, rows: np.ndarray) -> Spawn:
        return draw_spawn(self.sim, self.terrain, self._streams, rows, self.default_joint_pos,
                          self._joint_lo, self._joint_hi)

    def _push_kicks(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(envs, world xy velocity kicks) of the envs pushed this step, or None."""
        if not self._push_steps:
            return None
        step = self.episode_step
        due = torch.nonzero((step > 0) & (step % self._push_steps == 0))[:, 0].cpu().numpy()
        if not len(due):
            return None
        v = self.sim.randomization.push_vel
        return due, self._streams.uniform(due, -v, v, 2)

    def _sample_commands(self, rows: Tensor) -> None:
        """Fresh velocity commands for ``rows`` (on the device), each env from its own random stream."""
        c = self.sim.commands
        if "command" not in self.state:  # a family without a velocity command
            return
        cmd = self.state["command"]
        if not c.enabled:
            cmd[rows] = 0.0
            return
        lo = np.array([c.lin_vel_x[0], c.lin_vel_y[0], c.ang_vel_yaw[0]])
        hi = np.array([c.lin_vel_x[1], c.lin_vel_y[1], c.ang_vel_yaw[1]])
        cmd[rows] = torch.from_numpy(self._streams.uniform(rows.cpu().numpy(), lo, hi, 3)).to(cmd)

    def _range(self, entity: str, low: tuple[float, ...], high: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
        given = self.sim.entities.get(entity)
        lo, hi = (given.low, given.high) if given is not None else (low, high)
        return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)

    def _draw_entities(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Fresh-episode world positions (n, 3) of the family's entities (goals), each env from its stream."""
        return {name: self._streams.uniform(rows, lo, hi, 3) for name, (lo, hi) in self._entity_range.items()}

    # ------------------------------------------------------------------ the named-state fills
    def _constants(self, reference: Any) -> FillConstants:
        """The fill constants in ``reference``'s kind (numpy, or a tensor's dtype and device; kept once made)."""
        if isinstance(reference, np.ndarray):
            return self._host_constants
        key = (reference.device, reference.dtype)
        if key not in self._device_constants:
            host = self._host_constants
            self._device_constants[key] = FillConstants(*(like(reference, getattr(host, f)) for f in
                                                          ("default_joint_pos", "soft_lo", "soft_hi", "foot_radius")))
        return self._device_constants[key]

    def _joint_entry(self, source: str, q: Any, qd: Any, torques: Any) -> Any:
        """A joint-space entry of either fill, by its source name (None: not a joint-space source)."""
        if source == "joint_pos":
            return q
        if source == "joint_vel":
            return qd
        c = self._constants(q)
        if source == "joint_pos_rel":
            return q - c.default_joint_pos
        if source == "joint_limit_violation":
            xp = namespace(q)
            return xp.clip(c.soft_lo - q, 0.0, None) + xp.clip(q - c.soft_hi, 0.0, None)
        if source == "torques":
            return torques
        return None

    def _fill_joints(self, rows: np.ndarray | slice, raw: JointReadout) -> None:
        """The articulated fill: each entry from the readout array its ``source`` names (see lapp_cli.state)."""
        s = self._fill_target
        rows = self._fill_rows(rows)
        for name in s:
            var = self.family[name]
            src = var.source
            if src == "step":  # actions, last_actions, joint_acc, time: the step bookkeeping keeps them
                continue
            value = self._joint_entry(src, raw.q, raw.qd, raw.torques)
            if value is None:
                value = object_entry(src, var.target, raw)
            store(s[name], rows, value.reshape(s[name][rows].shape))

    def _fill(self, rows: np.ndarray | slice, raw: RawReadout) -> None:
        """The legged fill: the instantaneous entries of the state for ``rows`` from the simulator's raw
        readout (numpy, or torch on the device for ``fills_on_device``); entries the task does not read (not
        allocated) are not computed."""
        s, quat, pos = self._fill_target, raw.base_quat, raw.base_pos
        xp = namespace(quat)
        rows = self._fill_rows(rows)

        def put(name: str, value: Callable[[], Any]) -> None:
            if name in s:
                store(s[name], rows, value())

        put("base_pos", lambda: pos)
        put("base_lin_vel_world", lambda: raw.lin_vel_world)
        put("base_lin_vel", lambda: rotate_inverse(quat, raw.lin_vel_world))
        put("base_ang_vel", lambda: raw.ang_vel_body)
        put("base_ang_vel_world", lambda: raw.ang_vel_world)
        put("projected_gravity", lambda: gravity_in_body(quat))
        put("base_rpy", lambda: rpy(quat))
        put("base_flip_rpy", lambda: flip_rpy(quat))
        if "ground_height" in s or "base_height" in s:
            ground = self.terrain.height(pos[:, 0], pos[:, 1])
            put("ground_height", lambda: ground[:, None])
            put("base_height", lambda: (pos[:, 2] - ground)[:, None])

        c = self.sim.contact
        foot = raw.foot_force[:, :, 2] if c.foot_contact == "vertical" else norm3(raw.foot_force)
        contact = foot > c.foot_force
        put("feet_contact_forces", lambda: raw.foot_force)
        put("feet_contacts", lambda: contact)
        r, foot_pos, foot_vel, foot_ang = self._constants(pos).foot_radius, raw.foot_pos, raw.foot_vel, raw.foot_ang
        put("feet_heights", lambda: foot_pos[:, :, 2] - r - self.terrain.height(foot_pos[:, :, 0], foot_pos[:, :, 1]))
        # velocity of the sphere's lowest point: v + w x (0, 0, -r)
        put("feet_slip_speed", lambda: xp.hypot(foot_vel[:, :, 0] - r * foot_ang[:, :, 1],
                                                foot_vel[:, :, 1] + r * foot_ang[:, :, 0]) * contact)
        for name in ("joint_pos", "joint_vel", "joint_pos_rel", "joint_limit_violation", "torques"):
            put(name, lambda name=name: self._joint_entry(name, raw.q, raw.qd, raw.torques))  # type: ignore[misc]
        put("base_contact", lambda: xp.any(norm3(raw.base_forces) > c.body_force, axis=1)[:, None])

        def collisions() -> Any:
            hit = norm3(raw.collision_forces) > c.collision_force
            if raw.collision_member is not None:
                hit = (xp.astype(hit, raw.collision_member.dtype) @ raw.collision_member) > 0
            return xp.sum(xp.astype(hit, xp.float32), axis=1)[:, None]

        put("collisions", collisions)
