from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TASKS = ROOT / "tasks"
LAPP = shutil.which("lapp", path=str(Path(sys.executable).parent)) or "lapp"


@pytest.fixture
def task_dir(tmp_path: Path) -> Path:
    """A scratch folder with a copy of tasks/ and prompts/, for tests that write task files."""
    shutil.copytree(TASKS, tmp_path / "tasks")
    shutil.copytree(ROOT / "prompts", tmp_path / "prompts")
    return tmp_path / "tasks"
