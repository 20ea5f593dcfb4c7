"""The bimanual manipulation tasks' env-reward terms (the paper's appendix: Hand Over, Swing Cup, Kettle).

Each returns the unweighted term (num_envs,); the weights of the appendix's sums are in the task files.
Distances come from the bimanual family's state (``object_goal_distance``, ...), in metres.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from lapp_cli.rewards.registry import REWARD_TERMS
from lapp_cli.rewards.terms import State

if TYPE_CHECKING:
    from torch import Tensor


def _yaw_quat(like: Tensor, yaw: float) -> Tensor:
    """(num_envs, 4) unit quaternion of a rotation by ``yaw`` about the world z, w x y z."""
    q = like.new_zeros(like.shape[0], 4)
    q[:, 0], q[:, 3] = math.cos(yaw / 2.0), math.sin(yaw / 2.0)
    return q


def orientation_gap(quat: Tensor, goal_yaw: float) -> Tensor:
    """1 - <q, q_goal>^2 (0 at the goal orientation, 1 at the farthest), for a goal of a yaw alone."""
    return 1.0 - (quat * _yaw_quat(quat, goal_yaw)).sum(dim=1).square()


# --- Hand Over --------------------------------------------------------------------------------------------


@REWARD_TERMS.register(requires=("object_goal_distance",), scale=10.0 / 1.5)
def goal_proximity(state: State, scale: float) -> Tensor:
    """exp(-scale * object-goal distance): the appendix's toss reward (scale 10 / 1.5) and, with weight -0.1
    and scale 0.1, Swing Cup's goal-distance term."""
    return (-scale * state["object_goal_distance"][:, 0]).exp()


@REWARD_TERMS.register(requires=("goal_pos", "object_lin_vel"), weight=30.0, temperature=0.5)
def catch_as_written(state: State, weight: float, temperature: float) -> Tensor:
    """exp(-weight |goal position - object velocity| / temperature): the appendix's Hand Over catch reward as
    written (it subtracts a velocity from a position, so it stays near 0 for a goal 0.84 m from the origin)."""
    gap = (state["goal_pos"] - state["object_lin_vel"]).norm(dim=1)
    return (-weight * gap / temperature).exp()


@REWARD_TERMS.register(requires=("right_tips_to_object", "left_tips_to_object", "goal_pos", "object_lin_vel"),
                       threshold=0.03, penalty_weight=10.0)
def fingertip_touch_penalty(state: State, threshold: float, penalty_weight: float) -> Tensor:
    """The appendix's Hand Over penalty: catch_as_written x sigmoid(10 x fingertips within 3 cm) x 0.5 (use a
    negative weight); it scales with the catch term, as written."""
    near = ((state["right_tips_to_object"] < threshold).sum(dim=1) +
            (state["left_tips_to_object"] < threshold).sum(dim=1)).to(state["goal_pos"].dtype)
    catch = catch_as_written(state, 30.0, 0.5)
    return catch * (near * penalty_weight).sigmoid() * 0.5


# --- Swing Cup ---------------------------------------------------------------------------------------------


@REWARD_TERMS.register(requires=("left_palm_to_left_handle", "right_palm_to_right_handle"), temperature=0.25)
def handle_grasp(state: State, temperature: float) -> Tensor:
    """exp(-t d_right) + exp(-t d_left) - 1 with d each palm's distance to its handle: the appendix's grasp
    reward (weight 1) and its touch reward (the same sum, weight 0.125)."""
    right = (-temperature * state["right_palm_to_right_handle"][:, 0]).exp()
    left = (-temperature * state["left_palm_to_left_handle"][:, 0]).exp()
    return right + left - 1.0


@REWARD_TERMS.register(requires=("object_quat",), goal_yaw=-1.5708)
def cup_orientation_gap(state: State, goal_yaw: float) -> Tensor:
    """1 - <q, q_goal>^2 for a goal that is a yaw of ``goal_yaw`` rad (use a negative weight)."""
    return orientation_gap(state["object_quat"], goal_yaw)


@REWARD_TERMS.register(requires=("object_lin_vel",))
def object_speed(state: State) -> Tensor:
    """Speed of the object, m/s (use a negative weight)."""
    return state["object_lin_vel"].norm(dim=1)


# --- Kettle ------------------------------------------------------------------------------------------------


@REWARD_TERMS.register(requires=("spout_to_container",), temperature=1.0)
def spout_proximity(state: State, temperature: float) -> Tensor:
    """exp(-d / temperature), d the distance from the kettle's spout to the container's rim."""
    return (-state["spout_to_container"][:, 0] / temperature).exp()


@REWARD_TERMS.register(requires=("left_forefinger_to_handle",), temperature=0.5)
def kettle_grip(state: State, temperature: float) -> Tensor:
    """exp(-d / temperature), d the distance from the left forefinger to the kettle's handle."""
    return (-state["left_forefinger_to_handle"][:, 0] / temperature).exp()


@REWARD_TERMS.register(requires=("right_forefinger_to_container",), temperature=0.5)
def container_grip(state: State, temperature: float) -> Tensor:
    """exp(-d / temperature), d the distance from the right forefinger to the container's rim."""
    return (-state["right_forefinger_to_container"][:, 0] / temperature).exp()


@REWARD_TERMS.register(requires=("spout_to_container",), threshold=0.1)
def spout_over_container(state: State, threshold: float) -> Tensor:
    """1 while the spout is within ``threshold`` m of the container's rim (the appendix's task score)."""
    return (state["spout_to_container"][:, 0] < threshold).to(state["spout_to_container"].dtype)
