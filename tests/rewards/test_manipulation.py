"""The manipulation tasks' reward terms (the paper's appendix) rise toward their goals."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.unit


def yaw(angle: float) -> list[float]:
    return [math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]


def test_the_appendix_terms_rise_toward_their_goals() -> None:
    from lapp_cli.metrics.manipulation import rotation_to_yaw
    from lapp_cli.rewards import REWARD_TERMS

    def term(name: str, **state: list) -> np.ndarray:
        entry = REWARD_TERMS.get(name)
        tensors = {k: torch.tensor(v, dtype=torch.float32) for k, v in state.items()}
        return entry.fn(tensors, **entry.resolve_params({})).numpy()

    near_far = [[0.0], [0.05], [0.3]]
    toss = term("goal_proximity", object_goal_distance=near_far)
    assert toss[0] == pytest.approx(1.0) and toss[0] > toss[1] > toss[2] > 0
    quats = [yaw(-math.pi / 2), yaw(0.0), yaw(math.pi / 2)]  # at the goal, a quarter turn off, half a turn off
    np.testing.assert_allclose(term("cup_orientation_gap", object_quat=quats), [0.0, 0.5, 1.0], atol=1e-5)
    np.testing.assert_allclose(rotation_to_yaw(np.array(quats), -math.pi / 2), [0.0, math.pi / 2, math.pi],
                               atol=1e-3)
    grasp = term("handle_grasp", left_palm_to_left_handle=near_far, right_palm_to_right_handle=near_far)
    assert grasp[0] == pytest.approx(1.0) and grasp[0] > grasp[2]
    np.testing.assert_array_equal(term("spout_over_container", spout_to_container=near_far), [1.0, 1.0, 0.0])
    # the Hand Over catch term as the appendix writes it compares the goal position with the ball's velocity:
    # for the paper's goal, 0.84 m from the origin, it stays near 0 whatever the ball does
    still = term("catch_as_written", goal_pos=[[0.0, -0.64, 0.54]], object_lin_vel=[[0.0, 0.0, 0.0]])
    assert still[0] < 1e-20
