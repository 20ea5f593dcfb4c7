"""The predictor's features from the named state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lapp_cli.predictor import FeatureLayout
from lapp_cli.predictor.synthetic import labelled_pairs
from lapp_cli.spec.models import ObservationSpec, ObsTerm, StateSpec

torch.set_num_threads(1)

pytestmark = pytest.mark.unit


def test_features_from_named_state() -> None:
    layout = FeatureLayout.from_spec(StateSpec())
    assert layout.dim == 15  # command x, lin vel 3, ang vel 3, height, rpy 3, contacts 4
    assert layout.names()[:3] == ["command.vx", "base_lin_vel.x", "base_lin_vel.y"]
    seg = labelled_pairs(3, steps=5, seed=1).segments
    feats = layout.assemble(seg)
    assert feats.shape == (3, 2, 5, 15) and feats.dtype == np.float32
    np.testing.assert_array_equal(feats[..., 0], seg["command"][..., 0])
    np.testing.assert_array_equal(feats[..., 11:], seg["feet_contacts"])
    live = {k: torch.as_tensor(v[:, 0, -1]) for k, v in seg.items()}  # (num_envs, *shape)
    assert torch.equal(layout.assemble(live), torch.as_tensor(feats[:, 0, -1]))

    obs = ObservationSpec(policy=[ObsTerm(name="base_ang_vel", scale=0.25), ObsTerm(name="feet_contact_forces")])
    full = FeatureLayout.from_spec(StateSpec(predictor=["base_height"], predictor_include_obs=True,
                                             predictor_include_action=True), obs)  # command [0]: unused
    assert full.dim == 1 + 3 + 12 + 12 and full.variables[-1] == "actions"
    arrays = {"base_height": np.ones((2, 1)), "base_ang_vel": np.full((2, 3), 4.0),
              "feet_contact_forces": np.arange(24.0).reshape(2, 4, 3), "actions": np.zeros((2, 12))}
    out = full.assemble(arrays)
    np.testing.assert_array_equal(out[:, 1:4], 1.0)
    np.testing.assert_array_equal(out[1, 4:16], np.arange(12.0, 24.0))
    with pytest.raises(KeyError, match="actions"):
        full.assemble({k: v for k, v in arrays.items() if k != "actions"})
    with pytest.raises(ValueError, match="indices"):
        FeatureLayout.from_spec(StateSpec(predictor_components={"command": [3]}))
    with pytest.raises(KeyError, match="comand"):
        FeatureLayout.from_spec(StateSpec(predictor_components={"comand": [0]}))
    with pytest.raises(ValueError, match="observation spec"):
        FeatureLayout.from_spec(StateSpec(predictor_include_obs=True))
