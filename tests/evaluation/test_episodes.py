"""The episode recorder: each env's first episode as the step produced it."""

from __future__ import annotations

import pytest
import torch

from lapp_cli.evaluation.episodes import EpisodeRecorder
from lapp_cli.state import schema_for

pytestmark = pytest.mark.unit


# --- the recorder ---------------------------------------------------------------------------------


def test_recorder_keeps_each_envs_first_episode_as_the_step_produced_it() -> None:
    rec = EpisodeRecorder(["base_height", "feet_contacts"], num_envs=3, max_steps=5,
                          schema=schema_for("go2"))
    done_at = {0: 2, 1: 3}  # env 2 never finishes: cut at max_steps
    for t in range(8):
        state = {"base_height": torch.full((3, 1), float(t)), "feet_contacts": torch.full((3, 4), float(t % 2))}
        dones = torch.tensor([done_at.get(i) == t for i in range(3)])
        rec.on_step(state, dones)
        if dones.any():
            rec.on_reset(dones.nonzero().flatten())
    eps = rec.episodes()
    assert [len(e["base_height"]) for e in eps] == [3, 4, 5]
    assert eps[0]["base_height"][:, 0].tolist() == [0, 1, 2]  # the final (done) step is in, nothing after
    assert eps[1]["base_height"][:, 0].tolist() == [0, 1, 2, 3]
    assert eps[2]["feet_contacts"].shape == (5, 4)
    assert not rec.active.any()
