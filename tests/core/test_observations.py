"""ObservationBuilder: order, scaling, flattening, layout and noise."""

from __future__ import annotations

import pytest
import torch

from lapp_cli.observations import ObservationBuilder, ObsSlice
from lapp_cli.spec.models import ObservationSpec, ObsTerm
from lapp_cli.state import schema_for

pytestmark = pytest.mark.unit


GO2_STATE = schema_for("go2")  # the legged family's state schema, as the Go2 has it

N = 8


def make_state(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {name: torch.randn(N, *v.shape, generator=g) for name, v in GO2_STATE.items()}


def test_concatenates_scaled_entries_in_order():
    terms = [ObsTerm(name="base_ang_vel", scale=0.25), ObsTerm(name="feet_contact_forces", scale=0.1),
             ObsTerm(name="base_height")]
    obs = ObservationBuilder(terms, schema=GO2_STATE)
    assert obs.dim == 3 + 12 + 1
    assert obs.layout == [ObsSlice("base_ang_vel", 0, 3, 0.25), ObsSlice("feet_contact_forces", 3, 12, 0.1),
                          ObsSlice("base_height", 15, 1, 1.0)]
    s = make_state()
    out = obs(s, noise=False)
    assert out.shape == (N, 16) and out.dtype == torch.float32
    torch.testing.assert_close(out[:, :3], s["base_ang_vel"] * 0.25)
    # (N, 4, 3) flattens foot-major: FL x y z, FR x y z, ...
    torch.testing.assert_close(out[:, 3:15], s["feet_contact_forces"].reshape(N, 12) * 0.1)
    torch.testing.assert_close(out[:, 3 + 3 + 2], s["feet_contact_forces"][:, 1, 2] * 0.1)
    torch.testing.assert_close(out[:, 15], s["base_height"][:, 0])


def test_default_policy_observation_is_48_wide():
    obs = ObservationBuilder(ObservationSpec().policy, schema=GO2_STATE)
    assert obs.dim == 3 + 3 + 3 + 3 + 12 + 12 + 12
    assert [sl.name for sl in obs.layout][-1] == "actions" and obs.layout[-1].start == 36


def test_noise_is_uniform_before_scaling_and_only_when_asked():
    terms = [ObsTerm(name="joint_vel", scale=0.05, noise=1.5), ObsTerm(name="projected_gravity")]
    obs = ObservationBuilder(terms, generator=torch.Generator().manual_seed(1), schema=GO2_STATE)
    assert obs.has_noise
    s = {"joint_vel": torch.zeros(4096, 12), "projected_gravity": torch.ones(4096, 3)}
    clean = obs(s, noise=False)
    assert torch.equal(clean, torch.cat([torch.zeros(4096, 12), torch.ones(4096, 3)], dim=1))
    noisy = obs(s, noise=True)
    u = noisy[:, :12] / 0.05  # back to state units
    assert u.abs().max() <= 1.5 + 1e-5 and u.abs().max() > 1.45
    assert u.mean().abs() < 0.02 and abs(u.var().item() - 1.5 ** 2 / 3) < 0.02  # U(-a, a): var a^2 / 3
    assert torch.equal(noisy[:, 12:], torch.ones(4096, 3))  # the noise-free term stays exact
    assert not torch.equal(obs(s, noise=True), noisy)  # fresh noise each call


def test_noise_is_reproducible_with_a_seeded_generator():
    terms = [ObsTerm(name="base_lin_vel", noise=0.1)]
    s = make_state()
    a = ObservationBuilder(terms, generator=torch.Generator().manual_seed(7), schema=GO2_STATE)(s, noise=True)
    b = ObservationBuilder(terms, generator=torch.Generator().manual_seed(7), schema=GO2_STATE)(s, noise=True)
    assert torch.equal(a, b)


def test_errors_name_the_problem():
    with pytest.raises(KeyError, match="unknown state variable 'base_lin_vell'"):
        ObservationBuilder([ObsTerm(name="base_lin_vell")], schema=GO2_STATE)
    obs = ObservationBuilder([ObsTerm(name="command")], schema=GO2_STATE)
    with pytest.raises(ValueError, match="'command' has 2 values per env"):
        obs({"command": torch.zeros(N, 2)}, noise=False)
    with pytest.raises(ValueError, match="at least one term"):
        ObservationBuilder([], schema=GO2_STATE)
