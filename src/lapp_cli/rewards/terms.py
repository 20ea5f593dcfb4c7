"""The env-reward terms.  Each returns the *unweighted* term, shape (num_envs,).

Sign convention: a penalty returns a positive magnitude and gets a negative weight in the TOML; a reward
returns a positive value and gets a positive weight.  The backflip shaping terms (``pitch_rate``,
``gravity_rotation``) are signed by construction and take a weight of 1.

Only tensor methods are used (no ``import torch``), so the registry can be imported to validate a TOML.
Frames and units are those of ``lapp_cli.state``; contact order is FL FR RL RR.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

from lapp_cli.rewards.registry import REWARD_TERMS

if TYPE_CHECKING:
    from torch import Tensor

State = Mapping[str, "Tensor"]

FL, FR, RL, RR = 0, 1, 2, 3


def _contacts(state: State) -> Tensor:
    return state["feet_contacts"] > 0.5


# --- command tracking -------------------------------------------------------------------------------


@REWARD_TERMS.register(requires=("command", "base_lin_vel"), sigma=0.25)
def tracking_lin_vel(state: State, sigma: float) -> Tensor:
    """exp(-|v_xy command - v_xy|^2 / sigma): follow the commanded planar velocity (body frame)."""
    err = (state["command"][:, :2] - state["base_lin_vel"][:, :2]).square().sum(dim=1)
    return (-err / sigma).exp()


@REWARD_TERMS.register(requires=("command", "base_ang_vel"), sigma=0.25)
def tracking_ang_vel(state: State, sigma: float) -> Tensor:
    """exp(-(yaw-rate command - yaw rate)^2 / sigma): follow the commanded yaw rate (body frame)."""
    err = (state["command"][:, 2] - state["base_ang_vel"][:, 2]).square()
    return (-err / sigma).exp()


# --- base motion and attitude ---------------------------------------------------------------------


@REWARD_TERMS.register(requires=("base_lin_vel",))
def lin_vel_z(state: State) -> Tensor:
    """Squared vertical base velocity, body frame (use a negative weight)."""
    return state["base_lin_vel"][:, 2].square()


@REWARD_TERMS.register(requires=("base_ang_vel",))
def ang_vel_xy(state: State) -> Tensor:
    """Sum of squared roll and pitch rates, body frame (use a negative weight)."""
    return state["base_ang_vel"][:, :2].square().sum(dim=1)


@REWARD_TERMS.register(requires=("base_ang_vel",))
def ang_vel_x(state: State) -> Tensor:
    """Squared roll rate, body frame (use a negative weight)."""
    return state["base_ang_vel"][:, 0].square()


@REWARD_TERMS.register(requires=("base_ang_vel",))
def ang_vel_z(state: State) -> Tensor:
    """Squared yaw rate, body frame (use a negative weight).  With ``ang_vel_x``: any turn but one about the
    body y axis, 0 through a clean flip at any heading, where the world-frame rates of ``roll_rate_sq`` and
    ``yaw_rate_sq`` see the flip itself once the heading is off 0 or the lateral axis tilts."""
    return state["base_ang_vel"][:, 2].square()


@REWARD_TERMS.register(requires=("projected_gravity",))
def orientation(state: State) -> Tensor:
    """Sum of squared x/y components of projected gravity: 0 when level (use a negative weight)."""
    return state["projected_gravity"][:, :2].square().sum(dim=1)


@REWARD_TERMS.register(requires=("projected_gravity",))
def gravity_xy(state: State) -> Tensor:
    """Same quantity as ``orientation`` under the jump task's name: squared projected gravity x and y."""
    return state["projected_gravity"][:, :2].square().sum(dim=1)


@REWARD_TERMS.register(requires=("projected_gravity",))
def gravity_y(state: State) -> Tensor:
    """Squared projected gravity y: sideways tilt, free to pitch (backflip; use a negative weight)."""
    return state["projected_gravity"][:, 1].square()


@REWARD_TERMS.register(requires=("base_height",), target=0.34, temperature=5.0)
def base_height_exp(state: State, target: float, temperature: float) -> Tensor:
    """exp(-temperature * |h - target|), h = base height above the terrain (use a positive weight)."""
    return (-temperature * (state["base_height"][:, 0] - target).abs()).exp()


@REWARD_TERMS.register(requires=("base_height",), target=0.34)
def base_height_sq(state: State, target: float) -> Tensor:
    """(h - target)^2, h = base height above the terrain (use a negative weight)."""
    return (state["base_height"][:, 0] - target).square()


@REWARD_TERMS.register(requires=("base_height_max",))
def height_max(state: State) -> Tensor:
    """Highest base height above the terrain reached so far in the episode, m (jump/backflip reward)."""
    return state["base_height_max"][:, 0]


@REWARD_TERMS.register(requires=("base_ang_vel_world",))
def roll_rate_sq(state: State) -> Tensor:
    """Squared world-frame angular velocity about x (use a negative weight)."""
    return state["base_ang_vel_world"][:, 0].square()


@REWARD_TERMS.register(requires=("base_ang_vel_world",))
def yaw_rate_sq(state: State) -> Tensor:
    """Squared world-frame angular velocity about z (use a negative weight)."""
    return state["base_ang_vel_world"][:, 2].square()


@REWARD_TERMS.register(requires=("base_rpy",))
def roll_sq(state: State) -> Tensor:
    """Squared base roll angle (use a negative weight)."""
    return state["base_rpy"][:, 0].square()


@REWARD_TERMS.register(requires=("base_rpy",))
def pitch_sq(state: State) -> Tensor:
    """Squared base pitch angle (use a negative weight)."""
    return state["base_rpy"][:, 1].square()


@REWARD_TERMS.register(requires=("base_rpy",))
def yaw_sq(state: State) -> Tensor:
    """Squared base yaw angle (use a negative weight)."""
    return state["base_rpy"][:, 2].square()


@REWARD_TERMS.register(requires=("base_flip_rpy",))
def flip_roll_sq(state: State) -> Tensor:
    """Squared tilt of the body's lateral (y) axis out of the horizontal (use a negative weight): ``roll_sq``
    for a flip, whose Euler roll jumps to +-pi while the robot is upside down."""
    return state["base_flip_rpy"][:, 0].square()


@REWARD_TERMS.register(requires=("base_flip_rpy",))
def flip_yaw_sq(state: State) -> Tensor:
    """Squared heading of the body's lateral axis (use a negative weight): ``yaw_sq`` for a flip, whose
    Euler yaw jumps to +-pi while the robot is upside down."""
    return state["base_flip_rpy"][:, 2].square()


@REWARD_TERMS.register(requires=("base_lin_vel_world",))
def lin_vel_z_world_sq(state: State) -> Tensor:
    """Squared world-frame vertical velocity: a positive weight rewards leaving the ground fast (jump)."""
    return state["base_lin_vel_world"][:, 2].square()


@REWARD_TERMS.register(requires=("base_lin_vel_world",))
def lin_vel_x_forward_sq(state: State) -> Tensor:
    """relu(world vx)^2: forward drift only, backward motion is free (use a negative weight)."""
    return state["base_lin_vel_world"][:, 0].clamp(min=0.0).square()


# --- joints and actions ---------------------------------------------------------------------------


@REWARD_TERMS.register(requires=("torques",))
def torques(state: State) -> Tensor:
    """Sum of squared joint torques, N^2 m^2 (use a negative weight)."""
    return state["torques"].square().sum(dim=1)


@REWARD_TERMS.register(requires=("joint_acc",))
def dof_acc(state: State) -> Tensor:
    """Sum of squared joint accelerations, (rad/s^2)^2 (use a negative weight)."""
    return state["joint_acc"].square().sum(dim=1)


@REWARD_TERMS.register(requires=("actions", "last_actions"))
def action_rate(state: State) -> Tensor:
    """Sum of squared action changes since the previous policy step (use a negative weight)."""
    return (state["actions"] - state["last_actions"]).square().sum(dim=1)


@REWARD_TERMS.register(requires=("joint_limit_violation",))
def dof_pos_limits(state: State) -> Tensor:
    """Total distance of the joints outside their soft limits, rad (use a negative weight)."""
    return state["joint_limit_violation"].sum(dim=1)


# --- contacts -------------------------------------------------------------------------------------


@REWARD_TERMS.register(requires=("feet_touchdown", "feet_last_air_time", "command"),
                       offset=0.5, min_command=0.1)
def feet_air_time(state: State, offset: float, min_command: float) -> Tensor:
    """Sum over feet touching down this step of (flight time - offset); 0 when |command xy| <= min_command.

    Rewards flights longer than ``offset`` seconds and penalises shorter ones, only while asked to move.
    """
    touchdown = state["feet_touchdown"] > 0.5
    per_foot = (state["feet_last_air_time"] - offset) * touchdown
    moving = state["command"][:, :2].norm(dim=1) > min_command
    return per_foot.sum(dim=1) * moving


@REWARD_TERMS.register(requires=("collisions",))
def collision(state: State) -> Tensor:
    """Number of penalised bodies (thighs, calves) touching the ground (use a negative weight)."""
    return state["collisions"][:, 0]


@REWARD_TERMS.register(requires=("base_contact",))
def base_ground_contact(state: State) -> Tensor:
    """1 when the base or a hip touches the ground, else 0 (use a negative weight)."""
    return (state["base_contact"][:, 0] > 0.5).float()


@REWARD_TERMS.register(requires=("feet_contact_forces",), horizontal_min=5.0, vertical_max=1.0)
def stumble(state: State, horizontal_min: float, vertical_max: float) -> Tensor:
    """Feet pushed sideways (|F_xy| > horizontal_min N) while barely loaded (|F_z| < vertical_max N).

    That pattern means a foot hits a vertical surface such as a stair riser (use a negative weight).
    """
    forces = state["feet_contact_forces"]
    hit = (forces[..., :2].norm(dim=-1) > horizontal_min) & (forces[..., 2].abs() < vertical_max)
    return hit.float().sum(dim=1)


@REWARD_TERMS.register(requires=("feet_contacts",))
def diag_sync(state: State) -> Tensor:
    """1 when the diagonal pairs agree (FL == RR and FR == RL, a trot), else 0 (use a positive weight)."""
    c = _contacts(state)
    return ((c[:, FL] == c[:, RR]) & (c[:, FR] == c[:, RL])).float()


@REWARD_TERMS.register(requires=("feet_contacts",))
def foot_usage_lack(state: State) -> Tensor:
    """Number of feet not touching the ground (use a negative weight)."""
    return (~_contacts(state)).float().sum(dim=1)


# --- backflip shaping -----------------------------------------------------------------------------


def _within_turn(state: State, max_turn: float) -> Tensor:
    """True for a step that began short of ``max_turn`` rad of backward turn from upright (the step that
    completes the turn still counts)."""
    return state["last_base_pitch_unwrapped"][:, 0] > -max_turn


def _backward_turn(state: State, low: float, high: float) -> Tensor:
    """Backward turn since the last policy step counted only while ``base_pitch_unwrapped`` is in [low, high]
    rad, >= 0: flip_progress counts the first turn from upright, flip_overturn what comes after it."""
    last = state["last_base_pitch_unwrapped"][:, 0].clamp(min=low, max=high)
    return (last - state["base_pitch_unwrapped"][:, 0].clamp(min=low, max=high)).clamp(min=0.0)


@REWARD_TERMS.register(requires=("base_ang_vel", "last_base_pitch_unwrapped"), min_rate=-7.0, max_rate=5.0,
                       positive_scale=0.1, max_turn=math.inf)
def pitch_rate(state: State, min_rate: float, max_rate: float, positive_scale: float, max_turn: float) -> Tensor:
    """Signed backflip spin term on the body pitch rate r clamped to [min_rate, max_rate], rad/s.

    Backward rotation (nose up) is a negative pitch rate: -r is returned as a reward when r < 0, and
    -positive_scale * r (a smaller penalty) when r >= 0.  Use weight 1.  0 once the body has turned
    ``max_turn`` rad back from upright (the paper's term has no such limit: inf).
    """
    rate = state["base_ang_vel"][:, 1].clamp(min=min_rate, max=max_rate)
    return (-rate).where(rate < 0, -positive_scale * rate) * _within_turn(state, max_turn)


@REWARD_TERMS.register(requires=("base_rpy", "last_base_rpy"))
def pitch_progress(state: State) -> Tensor:
    """Positive part of the Euler pitch change since the last policy step, wrapped to [-pi, pi), rad.

    The Euler pitch folds at +-90 degrees: over a backward flip it rises only in the two quarters around
    upside down, so this pays there alone; ``flip_progress`` pays the whole turn.
    """
    delta = state["base_rpy"][:, 1] - state["last_base_rpy"][:, 1]
    delta = (delta + math.pi).remainder(2 * math.pi) - math.pi
    return delta.clamp(min=0.0)


@REWARD_TERMS.register(requires=("base_pitch_unwrapped", "last_base_pitch_unwrapped"), max_turn=2 * math.pi)
def flip_progress(state: State, max_turn: float) -> Tensor:
    """Backward (nose-up) turn about the body's lateral axis since the last policy step, rad, 0 when turning
    forward: the drop of ``base_pitch_unwrapped``, which counts on through full turns and ignores rolls and
    yaws, so it pays in every quarter of a backward flip (use a positive weight).  Only the turn down to
    ``-max_turn`` from upright counts: one flip pays, tumbling on through more turns does not."""
    return _backward_turn(state, low=-max_turn, high=math.inf)


@REWARD_TERMS.register(requires=("base_pitch_unwrapped", "last_base_pitch_unwrapped"), max_turn=2 * math.pi)
def flip_overturn(state: State, max_turn: float) -> Tensor:
    """Backward turn since the last policy step beyond ``max_turn`` rad from upright, rad (use a negative
    weight): what ``flip_progress`` stops paying for, so that spinning on past one flip costs instead of
    merely earning nothing and slowing down to land pays."""
    return _backward_turn(state, low=-math.inf, high=-max_turn)


@REWARD_TERMS.register(requires=("base_pitch_unwrapped", "projected_gravity", "feet_contacts"),
                       turn=2 * math.pi, margin=math.radians(30.0), threshold=0.8, min_feet=3)
def flip_landed(state: State, turn: float, margin: float, threshold: float, min_feet: int) -> Tensor:
    """1 per step standing after a backward flip: turned at least ``turn - margin`` rad back from upright,
    upright again (projected gravity z < -threshold) and at least ``min_feet`` feet on the ground."""
    turned = state["base_pitch_unwrapped"][:, 0] <= -(turn - margin)
    upright = state["projected_gravity"][:, 2] < -threshold
    standing = _contacts(state).sum(dim=1) >= min_feet
    return (turned & upright & standing).float()


@REWARD_TERMS.register(requires=("projected_gravity", "last_projected_gravity", "last_base_pitch_unwrapped"),
                       positive_scale=20.0, negative_scale=2.0, max_turn=math.inf)
def gravity_rotation(state: State, positive_scale: float, negative_scale: float, max_turn: float) -> Tensor:
    """Signed reward for the body-frame gravity x moving the way a backward flip moves it.

    With gravity g = (sin pitch, ., -cos pitch), a backflip first decreases g_x (while g_z < 0, upright
    half) and then increases it (g_z >= 0, upside-down half).  Returns positive_scale * |dg_x| when the
    change goes the desired way, -negative_scale * |dg_x| otherwise.  Use weight 1.  0 once the body has
    turned ``max_turn`` rad back from upright (the paper's term has no such limit: inf).
    """
    g = state["projected_gravity"]
    delta = g[:, 0] - state["last_projected_gravity"][:, 0]
    aligned = (-delta).where(g[:, 2] < 0, delta) > 0
    size = delta.abs()
    return (positive_scale * size).where(aligned, -negative_scale * size) * _within_turn(state, max_turn)
