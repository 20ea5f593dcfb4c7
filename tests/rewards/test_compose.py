"""RewardComposer: weighted per-step sum, parameter resolution, episode sums per env."""

from __future__ import annotations

import numpy as np
import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib
import torch

from lapp_cli.rewards import REWARD_TERMS
from lapp_cli.rewards.compose import RewardComposer
from lapp_cli.spec.models import RewardTermSpec
from tests.conftest import ROOT

pytestmark = pytest.mark.unit


def specs(**table) -> dict[str, RewardTermSpec]:
    return {name: RewardTermSpec.model_validate(value) for name, value in table.items()}


def state(vz, torques_row, cmd_x=1.0, vx=1.0) -> dict[str, torch.Tensor]:
    n = len(vz)
    return {
        "base_lin_vel": torch.tensor([[vx, 0.0, z] for z in vz]),
        "command": torch.tensor([[cmd_x, 0.0, 0.0]] * n),
        "torques": torch.tensor([torques_row] * n),
    }


def test_total_is_weighted_sum_per_step_without_dt():
    comp = RewardComposer(specs(lin_vel_z={"weight": -2.0}, torques={"weight": -0.5},
                                tracking_lin_vel={"weight": 1.5, "sigma": 0.5}), dt=0.02)
    s = state(vz=[0.0, 1.0, -2.0], torques_row=[1.0, 2.0] + [0.0] * 10, vx=0.5)
    total, per_term = comp(s)
    track = np.exp(-(1.0 - 0.5) ** 2 / 0.5)
    expected = -2.0 * np.array([0.0, 1.0, 4.0]) - 0.5 * 5.0 + 1.5 * track
    np.testing.assert_allclose(total.numpy(), expected, rtol=1e-6)
    assert set(per_term) == {"lin_vel_z", "torques", "tracking_lin_vel"}
    np.testing.assert_allclose(per_term["lin_vel_z"].numpy(), [0.0, -2.0, -8.0])
    np.testing.assert_allclose(sum(per_term.values()).numpy(), total.numpy(), rtol=1e-6)


def test_params_resolved_once_and_zero_weights_dropped():
    comp = RewardComposer(specs(feet_air_time={"weight": 1.0, "offset": 0.4}, lin_vel_z={"weight": 0.0}),
                          dt=0.02)
    assert comp.names == ["feet_air_time"]
    assert comp.terms[0].params == {"offset": 0.4, "min_command": 0.1}
    assert comp.requires == ("feet_touchdown", "feet_last_air_time", "command")


def test_unknown_term_or_param_raises():
    with pytest.raises(KeyError, match="did you mean 'lin_vel_z'"):
        RewardComposer(specs(lin_vel_zz={"weight": 1.0}), dt=0.02)
    with pytest.raises(ValueError, match="no parameter 'sigmaa'"):
        RewardComposer(specs(tracking_lin_vel={"weight": 1.0, "sigmaa": 0.2}), dt=0.02)


def test_episode_sums_accumulate_and_reset_per_env():
    comp = RewardComposer(specs(lin_vel_z={"weight": -1.0}, torques={"weight": 2.0}), dt=0.5)
    assert comp.episode_sums_and_reset(torch.tensor([0])) == {}
    row = [1.0] + [0.0] * 11
    for _ in range(3):
        comp(state(vz=[1.0, 2.0, 3.0], torques_row=row))
    done = comp.episode_sums_and_reset(torch.tensor([1]))
    np.testing.assert_allclose(done["lin_vel_z"].numpy(), [-12.0])
    np.testing.assert_allclose(done["torques"].numpy(), [6.0])
    comp(state(vz=[1.0, 2.0, 3.0], torques_row=row))
    mask = torch.tensor([True, True, False])
    per_second = comp.episode_sums_and_reset(mask, per_second=True)
    # env 0: four steps of -1 over 4 * 0.5 s; env 1 restarted one step ago: -4 over 0.5 s
    np.testing.assert_allclose(per_second["lin_vel_z"].numpy(), [-2.0, -8.0])
    np.testing.assert_allclose(comp.episode_sums_and_reset(torch.tensor([2]))["lin_vel_z"].numpy(), [-36.0])
    again = comp.episode_sums_and_reset(torch.tensor([0, 1, 2]))
    np.testing.assert_allclose(again["lin_vel_z"].numpy(), [0.0, 0.0, 0.0])


def test_total_does_not_alias_a_term():
    comp = RewardComposer(specs(lin_vel_z={"weight": 1.0}), dt=0.02)
    total, per_term = comp(state(vz=[2.0], torques_row=[0.0] * 12))
    total += 1.0
    assert per_term["lin_vel_z"].item() == 4.0


def test_task_reward_tables_compose():
    """Every task TOML's [reward] table resolves against the registry."""
    found = 0
    for path in sorted((ROOT / "tasks").glob("*.toml")):
        table = tomllib.loads(path.read_text()).get("reward")
        if table:
            found += 1
            comp = RewardComposer(specs(**table), dt=0.02)
            assert all(name in REWARD_TERMS for name in comp.names)
    assert found >= 1
