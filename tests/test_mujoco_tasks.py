"""Every task TOML in tasks/ builds a MuJoCo backend and runs 50 policy steps of random actions."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from lapp_backends.mujoco import MujocoBackend

from lapp_cli.validate import load_task

torch.set_num_threads(1)
TASKS = sorted((Path(__file__).resolve().parents[1] / "tasks").glob("*.toml"))


def test_there_are_task_files() -> None:
    assert TASKS, "tasks/*.toml is empty"


@pytest.mark.parametrize("path", TASKS, ids=[p.stem for p in TASKS])
def test_task_runs_fifty_random_steps(path: Path) -> None:
    spec = load_task(path, ["sim.num_envs=8"])
    backend = MujocoBackend(spec.sim)
    gen = torch.Generator().manual_seed(0)
    for _ in range(50):
        result = backend.step(torch.randn(8, backend.num_actions, generator=gen))
        assert result.info["nan_resets"] == 0
        backend.reset(result.dones)
    for name, tensor in backend.state.items():
        assert torch.isfinite(tensor).all(), name
    backend.close()
