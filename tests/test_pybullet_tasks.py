"""Every task TOML runs on PyBullet with only ``sim.backend=pybullet`` changed, and so does a short training run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from lapp_backends.pybullet import PybulletBackend
from lapp_backends.pybullet.support import SUPPORTED_TERRAINS

from lapp_cli.env import TaskEnv
from lapp_cli.spec import SpecError
from lapp_cli.training.loop import Trainer
from lapp_cli.training.run import _new_run
from lapp_cli.validate import load_task

from .conftest import SMALL, TASKS, legged_task_files

torch.set_num_threads(1)
TASK_FILES = legged_task_files()


def test_every_task_terrain_is_supported() -> None:
    kinds = {load_task(path).sim.terrain.type for path in TASK_FILES}
    assert kinds <= set(SUPPORTED_TERRAINS), kinds - set(SUPPORTED_TERRAINS)


@pytest.mark.parametrize("path", TASK_FILES, ids=[p.stem for p in TASK_FILES])
def test_task_runs_fifty_steps_through_the_task_env(path: Path) -> None:
    spec = load_task(path, ["sim.backend=pybullet", "sim.num_envs=4"])
    env = TaskEnv(spec)
    assert isinstance(env.backend, PybulletBackend)
    gen = torch.Generator().manual_seed(0)
    rewards = []
    for _ in range(50):
        out = env.step(torch.randn(4, env.num_actions, generator=gen))
        assert env.nan_resets == 0
        assert torch.isfinite(out.obs).all() and torch.isfinite(out.reward).all()
        rewards.append(out.reward)
    for name, tensor in env.state.items():
        assert torch.isfinite(tensor).all(), name
    assert torch.stack(rewards).std() > 0  # the reward terms see a moving robot
    env.close()


def test_an_unsupported_terrain_is_a_spec_error_naming_the_key() -> None:
    spec = load_task(TASKS / "plane.toml", ["sim.backend=pybullet", "sim.num_envs=1"])
    sim = spec.sim.model_copy(update={"terrain": spec.sim.terrain.model_copy(update={"type": "trimesh"})})
    with pytest.raises(SpecError, match="terrain 'trimesh' is not supported on pybullet") as info:
        TaskEnv(spec.model_copy(update={"sim": sim}))
    assert info.value.key == "sim.terrain.type"


def test_training_smoke_run_on_pybullet(tmp_path: Path) -> None:
    """tests/test_training.py's small full loop (scripted teacher), 3 iterations, on this backend."""
    spec = load_task(TASKS / "plane.toml", [*SMALL, f"train.run_dir={str(tmp_path / 'runs')!r}",
                                            "sim.backend=pybullet", "train.iterations=3"])
    trainer = Trainer(spec, _new_run(spec), log=lambda _msg: None)
    assert isinstance(trainer.env.backend, PybulletBackend)
    seen: list[dict] = []
    trainer.on_iteration = seen.append
    final = trainer.train()
    assert trainer.iteration == 2 and len(seen) == 3
    assert all(np.isfinite(info["env_reward"]) and np.isfinite(info["pref_reward"]) for info in seen)
    assert trainer.totals.refits == 2  # the initial fit and one refit (every 2 iterations)
    for name in ("policy.pt", "predictor", "dataset.npz", "trainer.pt", "meta.json"):
        assert (final / name).exists(), name
