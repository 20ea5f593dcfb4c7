"""The layer order is a contract that ``lint-imports`` checks (pyproject.toml ``[tool.importlinter]``)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT

LINT = Path(sys.executable).parent / "lint-imports"

pytestmark = pytest.mark.integration  # lint-imports in a subprocess


def lint(cwd: Path, pythonpath: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, **({"PYTHONPATH": str(pythonpath)} if pythonpath else {})}
    return subprocess.run([str(LINT), "--no-cache"], cwd=cwd, capture_output=True, text=True, env=env, timeout=300)


def test_the_tree_keeps_its_layers() -> None:
    out = lint(ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "0 broken" in out.stdout


def copy_tree(dest: Path) -> None:
    """The two packages as import names (``backends/`` installs as ``lapp_backends``), and the contracts."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(ROOT / "src" / "lapp_cli", dest / "lapp_cli", ignore=ignore)
    shutil.copytree(ROOT / "backends", dest / "lapp_backends", ignore=ignore)
    shutil.copyfile(ROOT / "pyproject.toml", dest / "pyproject.toml")


def test_an_upward_import_breaks_the_contract(tmp_path: Path) -> None:
    copy_tree(tmp_path)
    assert lint(tmp_path, tmp_path).returncode == 0  # the copy is what is checked, and it is clean
    errors = tmp_path / "lapp_cli" / "spec" / "errors.py"
    upward = "\n\ndef _upward() -> None:\n    from lapp_cli.training import run  # noqa\n"
    errors.write_text(errors.read_text() + upward)
    out = lint(tmp_path, tmp_path)
    assert out.returncode == 1, out.stdout
    assert "lapp_cli.spec.errors -> lapp_cli.training.run" in out.stdout


def test_a_backend_importing_another_breaks_the_contract(tmp_path: Path) -> None:
    copy_tree(tmp_path)
    support = tmp_path / "lapp_backends" / "pybullet" / "support.py"
    support.write_text(support.read_text() + "\n\nimport lapp_backends.mujoco.model  # noqa\n")
    out = lint(tmp_path, tmp_path)
    assert out.returncode == 1, out.stdout
    assert "lapp_backends.pybullet is not allowed to import lapp_backends.mujoco" in out.stdout
