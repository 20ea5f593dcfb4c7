"""Bookkeeping shared by every backend, so the named state means the same thing on each simulator."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from lapp_backends.base import StepResult
from lapp_backends.rotations import from_pitch

if TYPE_CHECKING:
    from lapp_backends.streams import EnvStreams
    from lapp_backends.terrain import Terrain

    from lapp_cli.spec.models import ControlSpec, SimSpec, TerminationSpec


def update_feet_air(state: dict[str, np.ndarray], last_contact: np.ndarray, dt: float) -> None:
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
    state["feet_touchdown"][:] = touchdown
    np.copyto(state["feet_last_air_time"], air, where=touchdown)
    air[filtered] = 0.0
    last_contact[:] = contact


def update_previous_step_entries(state: dict[str, np.ndarray], last_joint_vel: np.ndarray,
                                 last_contact: np.ndarray, dt: float) -> None:
    """joint_acc, touch-downs / air times and base_height_max: the entries that need the previous step."""
    np.subtract(state["joint_vel"], last_joint_vel, out=state["joint_acc"])
    state["joint_acc"] /= dt
    update_feet_air(state, last_contact, dt)
    np.maximum(state["base_height_max"], state["base_height"], out=state["base_height_max"])


def terminated(termination: TerminationSpec, state: dict[str, np.ndarray]) -> np.ndarray:
    """Bool (num_envs,): the task's termination conditions on the named state."""
    out = np.zeros(state["base_contact"].shape[0], dtype=bool)
    if termination.base_contact:
        out |= state["base_contact"][:, 0] > 0
    if termination.max_roll is not None:
        out |= np.abs(state["base_rpy"][:, 0]) > termination.max_roll
    if termination.max_pitch is not None:
        out |= np.abs(state["base_rpy"][:, 1]) > termination.max_pitch
    if termination.min_base_height is not None:
        out |= state["base_height"][:, 0] < termination.min_base_height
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
    lo, hi = init.joint_pos_scale
    joints = np.clip(default_pose * st.uniform(rows, lo, hi, len(default_pose)), joint_lo, joint_hi)
    base_vel = np.zeros((n, 6))
    if init.base_vel > 0:
        base_vel = st.uniform(rows, -init.base_vel, init.base_vel, 6)
    return Spawn(np.column_stack([xy, ground + height]), quat, joints, base_vel)


def start_episodes(state: dict[str, np.ndarray], rows: np.ndarray, last_joint_vel: np.ndarray,
                   last_contact: np.ndarray) -> None:
    """Clear the history entries of freshly reset envs (after their state was read)."""
    for name in ("actions", "last_actions", "joint_acc", "feet_air_time", "feet_last_air_time",
                 "feet_touchdown", "time"):
        state[name][rows] = 0.0
    state["last_base_rpy"][rows] = state["base_rpy"][rows]
    state["last_projected_gravity"][rows] = state["projected_gravity"][rows]
    state["base_height_max"][rows] = state["base_height"][rows]
    last_joint_vel[rows] = state["joint_vel"][rows]
    last_contact[rows] = state["feet_contacts"][rows] > 0


def begin_step(state: dict[str, np.ndarray], actions: Any, control: ControlSpec, default_pose: np.ndarray,
               target: np.ndarray, last_joint_vel: np.ndarray) -> None:
    """Store this step's actions (clipped) and the previous step's entries; write the PD targets."""
    a = np.asarray(actions.detach().cpu().numpy() if hasattr(actions, "detach") else actions, dtype=np.float32)
    state["last_actions"][:] = state["actions"]
    np.clip(a, -control.clip_actions, control.clip_actions, out=state["actions"])
    np.multiply(state["actions"], control.action_scale, out=target)
    target += default_pose
    state["last_base_rpy"][:] = state["base_rpy"]
    state["last_projected_gravity"][:] = state["projected_gravity"]
    last_joint_vel[:] = state["joint_vel"]


def finish_step(state: dict[str, np.ndarray], failed: np.ndarray, termination: TerminationSpec,
                episode_step: np.ndarray, max_episode_length: int, resample_steps: int,
                sample_commands: Callable[[np.ndarray], None]) -> StepResult:
    """Terminations, time-outs and command resampling at the end of a policy step; invalid physics
    (``failed``) terminates those envs and is zeroed so rewards and observations stay finite until reset."""
    import torch

    nan_resets = int(failed.sum())
    if nan_resets:
        for arr in state.values():
            np.nan_to_num(arr, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
    ended = terminated(termination, state) | failed
    time_outs = (episode_step >= max_episode_length) & ~ended
    due = np.flatnonzero((episode_step % resample_steps == 0) & ~ended & ~time_outs)
    if len(due):
        sample_commands(due)
    return StepResult(terminated=torch.from_numpy(ended), time_outs=torch.from_numpy(time_outs),
                      info={"nan_resets": nan_resets})


def ground_height_tensor(terrain: Terrain, x: Any, y: Any) -> Any:
    """``Terrain.height`` for torch tensors (the Backend protocol's ``ground_height``)."""
    import torch

    h = terrain.height(np.asarray(x.detach().cpu().numpy()), np.asarray(y.detach().cpu().numpy()))
    return torch.from_numpy(h.astype(np.float32))
