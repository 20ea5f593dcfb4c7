"""What the PyBullet backend supports: every task's terrain, and one error naming the key for the rest."""

from __future__ import annotations

import pytest
import torch
from lapp_backends.pybullet.support import SUPPORTED_TERRAINS

from lapp_cli.env import TaskEnv
from lapp_cli.spec import SpecError
from lapp_cli.validate import load_task
from tests.conftest import TASKS, legged_task_files

torch.set_num_threads(1)


TASK_FILES = legged_task_files()


@pytest.mark.unit
def test_every_task_terrain_is_supported() -> None:
    kinds = {load_task(path).sim.terrain.type for path in TASK_FILES}
    assert kinds <= set(SUPPORTED_TERRAINS), kinds - set(SUPPORTED_TERRAINS)


@pytest.mark.integration
def test_an_unsupported_terrain_is_a_spec_error_naming_the_key() -> None:
    spec = load_task(TASKS / "plane.toml", ["sim.backend=pybullet", "sim.num_envs=1"])
    sim = spec.sim.model_copy(update={"terrain": spec.sim.terrain.model_copy(update={"type": "trimesh"})})
    with pytest.raises(SpecError, match="terrain 'trimesh' is not supported on pybullet") as info:
        TaskEnv(spec.model_copy(update={"sim": sim}))
    assert info.value.key == "sim.terrain.type"
