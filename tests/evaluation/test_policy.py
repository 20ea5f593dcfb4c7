"""The evaluation spec: a fixed command, randomisation off."""

from __future__ import annotations

import pytest

from lapp_cli.evaluation.policy import eval_spec
from lapp_cli.validate import load_task
from tests.conftest import TASKS

pytestmark = pytest.mark.unit


# --- the evaluation spec --------------------------------------------------------------------------


def test_eval_spec_fixes_the_command_and_turns_randomisation_off(plane, backflip) -> None:
    rough = load_task(TASKS / "plane.toml", ["sim.randomization.friction=[0.5, 1.2]",
                                             "sim.randomization.push_interval_s=5.0"])
    spec = eval_spec(rough, num_envs=7)
    assert spec.sim.num_envs == 7 and spec.sim.commands.lin_vel_x == (1.5, 1.5)
    assert spec.sim.commands.lin_vel_y == (0.0, 0.0) and spec.sim.commands.ang_vel_yaw == (0.0, 0.0)
    assert spec.sim.randomization.friction is None and spec.sim.randomization.push_interval_s is None
    assert rough.sim.randomization.friction == (0.5, 1.2), "the run's spec must not change"
    assert eval_spec(rough, 1, randomize=True).sim.randomization.friction == (0.5, 1.2)
    assert eval_spec(plane, 1, command=0.8).sim.commands.lin_vel_x == (0.8, 0.8)
    assert eval_spec(load_task(TASKS / "stairs.toml"), 1).sim.commands.lin_vel_x == (1.0, 1.0)
    flipping = eval_spec(backflip, 1)
    assert not flipping.sim.commands.enabled and flipping.sim.randomization.air_start_fraction == 0.0
