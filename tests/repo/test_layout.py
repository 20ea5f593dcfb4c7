"""The layout of tests/ (tests/README.md): every test file mirrors a module that exists or is an end-to-end
scenario under tests/e2e, and every collected test carries exactly one tier marker."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import DESELECTED, ROOT

pytestmark = pytest.mark.unit

TESTS = ROOT / "tests"
TIERS = ("unit", "integration", "e2e")
# the packages under src/lapp_cli (spec, labels, predictor, ...) and under backends/ (mujoco, pybullet, warp, robots)
SUBPACKAGES = tuple(sorted(p.parent.name for p in (ROOT / "src" / "lapp_cli").glob("*/__init__.py")))
SIMULATORS = tuple(sorted(p.parent.name for p in (ROOT / "backends").glob("*/__init__.py")))


def mirrored(test_file: Path) -> Path | None:
    """The source file ``tests/<dir>/test_<m>.py`` stands for (None: tests/e2e names a scenario and tests/repo a
    check of the repository as a whole, not a module);
    raises ValueError for a test file outside the layout."""
    *dirs, name = test_file.relative_to(TESTS).parts
    module = name.removeprefix("test_").removesuffix(".py")
    if dirs in (["e2e"], ["repo"]):
        return None
    if dirs == ["core"]:
        return ROOT / "src" / "lapp_cli" / f"{module}.py"
    if len(dirs) == 1 and dirs[0] in SUBPACKAGES:
        folder = ROOT / "src" / "lapp_cli" / dirs[0]
        return folder / ("__init__.py" if module == dirs[0] else f"{module}.py")
    if dirs == ["backends"]:
        return ROOT / "backends" / ("__init__.py" if module == "backends" else f"{module}.py")
    if len(dirs) == 2 and dirs[0] == "backends" and dirs[1] in SIMULATORS:
        folder = ROOT / "backends" / dirs[1]
        return folder / ("__init__.py" if module == dirs[1] else f"{module}.py")
    raise ValueError(f"{test_file.relative_to(ROOT)}: not a folder of the layout (tests/README.md)")


def layout_problems() -> list[str]:
    problems = []
    for path in sorted(TESTS.rglob("*.py")):
        rel = path.relative_to(ROOT)
        if path.is_relative_to(TESTS / "data") or path.name in ("__init__.py", "conftest.py"):
            continue
        if not path.name.startswith("test_"):
            problems.append(f"{rel}: helpers go in the conftest.py of the folders that use them")
            continue
        try:
            source = mirrored(path)
        except ValueError as exc:
            problems.append(str(exc))
            continue
        if source is not None and not source.is_file():
            problems.append(f"{rel}: mirrors {source.relative_to(ROOT)}, which does not exist")
    for folder in sorted({p.parent for p in TESTS.rglob("test_*.py")}):
        if not folder.is_relative_to(TESTS / "data") and not (folder / "__init__.py").is_file():
            problems.append(f"{folder.relative_to(ROOT)}: no __init__.py (equal basenames in two folders collide)")
    return problems


def test_every_test_file_mirrors_an_existing_module_or_is_an_e2e_scenario() -> None:
    assert layout_problems() == []


def test_the_layout_rule_maps_a_module_to_its_test_file_and_refuses_strays() -> None:
    assert {"spec", "labels", "predictor", "training", "evaluation", "rewards", "metrics", "sweep"} <= set(SUBPACKAGES)
    assert {"mujoco", "pybullet", "warp", "robots"} <= set(SIMULATORS) and "core" not in SUBPACKAGES
    assert mirrored(TESTS / "training" / "test_schedule.py") == ROOT / "src/lapp_cli/training/schedule.py"
    assert mirrored(TESTS / "labels" / "test_labels.py") == ROOT / "src/lapp_cli/labels/__init__.py"
    assert mirrored(TESTS / "core" / "test_cli.py") == ROOT / "src/lapp_cli/cli.py"
    assert mirrored(TESTS / "backends" / "mujoco" / "test_mujoco.py") == ROOT / "backends/mujoco/__init__.py"
    assert mirrored(TESTS / "backends" / "test_terrain.py") == ROOT / "backends/terrain.py"
    assert mirrored(TESTS / "e2e" / "test_anything.py") is None
    assert mirrored(TESTS / "repo" / "test_layout.py") is None
    for stray in (TESTS / "test_run_safety.py", TESTS / "core" / "more" / "test_cli.py", TESTS / "misc" / "test_x.py"):
        with pytest.raises(ValueError, match="not a folder of the layout"):
            mirrored(stray)


def tier_problems(items: list[pytest.Item]) -> list[str]:
    problems = []
    for item in items:
        tiers = sorted({m.name for m in item.iter_markers() if m.name in TIERS})
        if len(tiers) != 1:
            problems.append(f"{item.nodeid}: {' and '.join(tiers) or 'no tier marker'}")
    return problems


def test_every_collected_test_carries_exactly_one_tier_marker(request: pytest.FixtureRequest) -> None:
    items = [*request.session.items, *DESELECTED]
    on_disk = {p for p in TESTS.rglob("test_*.py") if not p.is_relative_to(TESTS / "data")}
    if on_disk <= {Path(item.path) for item in items}:  # this session collected the whole suite: check its items
        assert tier_problems(items) == []
        return
    none = f"not ({' or '.join(TIERS)})"  # a session of some files only: collect the suite in a pytest of its own
    doubles = " or ".join(f"({a} and {b})" for i, a in enumerate(TIERS) for b in TIERS[i + 1:])
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}  # not one of xdist's workers
    out = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider",
                          "-m", f"{none} or {doubles}", str(TESTS)], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=300)
    items = [line for line in out.stdout.splitlines() if "::" in line]
    assert out.returncode == 5 and items == [], (  # 5: nothing collected once the tiers are deselected
        f"tests with no tier marker or with two of {TIERS}:\n" + "\n".join(items) + "\n" + out.stdout[-2000:])
