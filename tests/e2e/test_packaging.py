"""The wheel: every subpackage listed, the backends under `lapp_backends`, the tasks and prompts shipped as data
that an installed `lapp` finds (the slow end-to-end check, a clean venv, is .ci/wheel_check.sh)."""

from __future__ import annotations

import ast
import fnmatch
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib
from tests.conftest import ROOT

pytestmark = pytest.mark.xdist_group("wheel")


CONFIG = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
PACKAGES: list[str] = CONFIG["packages"]
PACKAGE_DIR: dict[str, str] = CONFIG["package-dir"]
PACKAGE_DATA: dict[str, list[str]] = CONFIG["package-data"]
# Data folders installed inside lapp_cli (no __init__.py, not imported), with the files they must ship.
DATA = {"lapp_cli.data.tasks": ("tasks", "*.toml"), "lapp_cli.data.prompts": ("prompts", "*.md"),
        "lapp_cli.data.zoo": ("zoo", "**/*")}


def _data_files(folder: Path, pattern: str) -> list[str]:
    """The files of a data folder that ``pattern`` finds, as paths relative to it (the zoo's are nested)."""
    return sorted(f.relative_to(folder).as_posix() for f in folder.glob(pattern) if f.is_file())


def _source_dir(package: str) -> Path:
    """The source folder of ``package`` by the package-dir mapping (the longest mapped prefix wins)."""
    parts = package.split(".")
    for n in range(len(parts), 0, -1):
        prefix = ".".join(parts[:n])
        if prefix in PACKAGE_DIR:
            return ROOT / PACKAGE_DIR[prefix] / Path(*parts[n:])
    raise AssertionError(f"{package} has no package-dir mapping")


def _code_packages() -> set[str]:
    """Every folder with an __init__.py under src/lapp_cli and backends/, as the name it installs under."""
    found = set()
    for name, folder in (("lapp_cli", ROOT / "src" / "lapp_cli"), ("lapp_backends", ROOT / "backends")):
        for init in folder.rglob("__init__.py"):
            if "__pycache__" in init.parts:
                continue
            rel = init.parent.relative_to(folder)
            found.add(".".join((name, *rel.parts)))
    return found


@pytest.mark.unit
def test_packages_list_matches_the_folders() -> None:
    assert len(PACKAGES) == len(set(PACKAGES)), "a package is listed twice"
    code = set(PACKAGES) - set(DATA)
    assert code == _code_packages(), (
        "[tool.setuptools] packages in pyproject.toml must list every folder with an __init__.py "
        f"(missing: {sorted(_code_packages() - code)}, stale: {sorted(code - _code_packages())})")
    assert set(DATA) <= set(PACKAGES)
    assert "backends" not in PACKAGES and not any(p.startswith("backends.") for p in PACKAGES)
    for package in PACKAGES:
        assert _source_dir(package).is_dir(), package


@pytest.mark.unit
def test_data_globs_cover_the_shipped_files() -> None:
    for package, (folder, pattern) in DATA.items():
        assert PACKAGE_DIR[package] == folder
        files = _data_files(ROOT / folder, pattern)
        assert files, folder
        globs = PACKAGE_DATA[package]
        for f in files:
            assert any(fnmatch.fnmatch(f, g) for g in globs), f"{folder}/{f} not covered by {globs}"
        assert not (ROOT / folder / "__init__.py").exists(), f"{folder}/ is data, not a package"


def _copy_sources(dest: Path) -> None:
    """What the wheel is built from (built out of the tree, so the checkout gets no build/ folder)."""
    shutil.copy(ROOT / "pyproject.toml", dest)
    shutil.copy(ROOT / "README.md", dest)
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for folder in {PACKAGE_DIR[p].split("/")[0] for p in PACKAGE_DIR}:
        shutil.copytree(ROOT / folder, dest / folder, ignore=skip)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = tmp_path_factory.mktemp("src")
    out = tmp_path_factory.mktemp("wheel")
    _copy_sources(src)
    # Offline with this venv's setuptools (>= 70.1 builds wheels by itself), else pip fetches it (isolated).
    try:
        import setuptools

        offline = tuple(map(int, setuptools.__version__.split(".")[:2])) >= (70, 1)
    except ImportError:
        offline = False
    isolation = ["--no-build-isolation"] if offline else []
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", *isolation, "-q", "-w", str(out), str(src)],
                   check=True, cwd=src, timeout=300)
    (built,) = out.glob("lapp_cli-*.whl")
    return built


@pytest.mark.e2e
def test_wheel_ships_code_tasks_and_prompts(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for package in PACKAGES:
        folder = _source_dir(package)
        target = package.replace(".", "/")
        if package in DATA:
            _, pattern = DATA[package]
            expected = _data_files(folder, pattern)
        else:
            expected = [f.name for f in folder.glob("*.py")]
        missing = [n for n in expected if f"{target}/{n}" not in names]
        assert not missing, f"{target}: {missing} not in the wheel"
    tops = {n.split("/")[0] for n in names}
    assert {"lapp_cli", "lapp_backends"} <= tops
    assert not tops & {"backends", "tasks", "prompts", "zoo", "src"}, tops
    # Every task's template lies where find_file looks: one folder up from the task file.
    for toml in (ROOT / "tasks").glob("*.toml"):
        for line in toml.read_text().splitlines():
            if line.strip().startswith("template"):
                template = line.split("=", 1)[1].strip().strip('"')
                assert f"lapp_cli/data/{template}" in names, (toml.name, template)


@pytest.mark.e2e
def test_unpacked_wheel_finds_its_tasks(wheel: Path, tmp_path: Path) -> None:
    """The installed layout (no source checkout beside it) lists and validates the shipped tasks."""
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    empty = tmp_path / "empty"
    empty.mkdir()
    code = ("import lapp_cli, lapp_backends\n"
            "from lapp_cli.tasks import list_tasks, resolve_task, shipped_dir\n"
            "from lapp_cli.validate import load_task\n"
            f"assert lapp_cli.__file__.startswith({str(site)!r}), lapp_cli.__file__\n"
            f"assert lapp_backends.__file__.startswith({str(site)!r}), lapp_backends.__file__\n"
            "assert shipped_dir().name == 'data', shipped_dir()\n"
            "print(sorted(p.stem for p in list_tasks()))\n"
            "load_task(resolve_task('plane'))\n")
    env = {**os.environ, "PYTHONPATH": str(site)}
    env.pop("LAPP_TASKS_DIR", None)
    out = subprocess.run([sys.executable, "-c", code], cwd=empty, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert "'plane'" in out.stdout
    assert len(ast.literal_eval(out.stdout)) == len(list((ROOT / "tasks").glob("*.toml")))


@pytest.mark.e2e
def test_unpacked_wheel_finds_its_zoo(wheel: Path, tmp_path: Path) -> None:
    """The installed layout resolves zoo:plane-walk to the copy inside the wheel, files matching its card, and
    `lapp zoo list` lists it as shipped."""
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    empty = tmp_path / "empty"
    empty.mkdir()
    code = ("from typer.testing import CliRunner\n"
            "from lapp_cli.cli import app\n"
            "from lapp_cli.training.rundir import RunDir\n"
            "run = RunDir.find('zoo:plane-walk')\n"
            f"assert str(run.path).startswith({str(site)!r}), run.path\n"
            "print(run.select_checkpoint('latest')[0].name)\n"
            "result = CliRunner().invoke(app, ['zoo', 'list'], env={'COLUMNS': '200'})\n"
            "assert result.exit_code == 0, result.output\n"
            "print(result.output)\n")
    env = {**os.environ, "PYTHONPATH": str(site)}
    env.pop("LAPP_ZOO_DIR", None)
    out = subprocess.run([sys.executable, "-c", code], cwd=empty, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("000300\n")
    row = next(line for line in out.stdout.splitlines() if "plane-walk" in line)
    assert "shipped" in row and "match the card" in row
