from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TASKS = ROOT / "tasks"
# the warp tests' device: cpu here; on a GPU machine LAPP_TEST_WARP_DEVICE=cuda runs them there
WARP_DEVICE = os.environ.get("LAPP_TEST_WARP_DEVICE", "cpu")
LAPP = shutil.which("lapp", path=str(Path(sys.executable).parent)) or "lapp"


def legged_task_files() -> list[Path]:
    """The shipped tasks of legged robots: the ones PyBullet builds (the Shadow Hands' run on MuJoCo only)."""
    from lapp_backends.robots import resolve_robot

    from lapp_cli.validate import load_task

    return [p for p in sorted(TASKS.glob("*.toml")) if resolve_robot(load_task(p).sim.robot).family == "legged"]


# Small but real training settings: every stage of the loop runs (initial labels, refits, FIFO turnover,
# PPO updates, checkpoints) in seconds.
SMALL = [
    "sim.num_envs=16", "train.iterations=6", "train.save_interval=2",
    "preference.initial_pairs=24", "preference.dataset_size=28", "preference.relabel_interval=2",
    "preference.pairs_per_iteration=2", "preference.layers=1", "preference.embed_dim=16", "preference.heads=2",
    "preference.ensemble_size=3", "preference.keep=2", "preference.n_min=2", "preference.n_max=4",
    "preference.background=false", "ppo.actor_hidden=[32, 32]", "ppo.critic_hidden=[32, 32]",
    "ppo.num_steps_per_env=12", "ppo.num_mini_batches=2",
]


@pytest.fixture
def task_dir(tmp_path: Path) -> Path:
    """A scratch folder with a copy of tasks/ and prompts/, for tests that write task files."""
    shutil.copytree(TASKS, tmp_path / "tasks")
    shutil.copytree(ROOT / "prompts", tmp_path / "prompts")
    return tmp_path / "tasks"
