"""The rollout-side preference reward: r_p after a mid-episode predictor swap equals the true window's."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lapp_cli.pairs import PairSet
from lapp_cli.predictor import PreferenceReward, fit_pairs
from lapp_cli.spec.models import PreferenceSpec, StateSpec
from lapp_cli.training.preference import PreferenceListener

pytestmark = pytest.mark.integration


STATE = StateSpec(predictor=["base_lin_vel", "feet_contacts"], predictor_components={})
SIZE = {"base_lin_vel": 3, "feet_contacts": 4}


def fitted(seed: int) -> PreferenceReward:
    rng = np.random.default_rng(seed)
    segments = {k: rng.normal(size=(40, 2, 12, n)).astype(np.float32) for k, n in SIZE.items()}
    pairs = PairSet.new(segments)
    pairs.label[:] = (segments["base_lin_vel"][:, 1, :, 0].sum(1) > segments["base_lin_vel"][:, 0, :, 0].sum(1))
    spec = PreferenceSpec(seq_len=4, layers=2, embed_dim=16, heads=2, ensemble_size=2, keep=1, n_min=1, n_max=2)
    return fit_pairs(pairs, spec, STATE, seed=seed)[0]


def test_swap_mid_episode_keeps_the_real_history() -> None:
    first, second = fitted(0), fitted(1)
    listener = PreferenceListener(num_envs=3, beta=1.0)
    listener.set_model(first)
    gen = torch.Generator().manual_seed(0)
    rows = []
    for t in range(7):
        state = {k: torch.randn(3, n, generator=gen) for k, n in SIZE.items()}
        listener.on_step(state, torch.zeros(3, dtype=torch.bool))
        rows.append(first.features(state))
        if t == 4:
            listener.on_reset(torch.tensor([1]))  # env 1 starts a new episode after step 4
        if t == 5:
            listener.set_model(second)  # swapped in mid-episode, before step 6
    window = torch.stack(rows[-4:], 1)  # steps 3..6
    expected = second(window, valid_steps=torch.tensor([4, 2, 4]))  # env 1: only steps 5 and 6 are its episode
    torch.testing.assert_close(listener.last_reward(), expected, rtol=1e-5, atol=1e-6)
