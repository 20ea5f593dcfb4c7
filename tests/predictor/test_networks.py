"""The predictor network: a step's reward sees exactly its window."""

from __future__ import annotations

import pytest
import torch

from lapp_cli.predictor import NetConfig
from lapp_cli.predictor.networks import init_params, step_rewards

torch.set_num_threads(1)

pytestmark = pytest.mark.unit


def test_reward_sees_exactly_the_last_seq_len_steps() -> None:
    # float64 and strong residual writes, so that the influence of the oldest window step (a chain through
    # every block) stands far above rounding
    cfg = NetConfig("transformer", 5, 8, 6, 16, 4)
    params = {k: v.double() * ((30 if k.split(".")[-2] in ("proj", "out") else 4)
                               if k.endswith(".w") and "ln" not in k else 1)
              for k, v in init_params(cfg, [torch.Generator().manual_seed(0)]).items()}
    x = torch.randn(1, 1, 20, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    base = step_rewards(params, cfg, x)[0, 0, 15]
    for back in range(10):
        moved = x.clone()
        moved[0, 0, 15 - back] += 3.0
        change = (step_rewards(params, cfg, moved)[0, 0, 15] - base).abs()
        assert change > 1e-12 if back < 8 else change == 0, back
