"""`lapp tasks`: task lookup by name (local, $LAPP_TASKS_DIR, shipped), list and schema at any width."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from lapp_cli.spec.models import schema_rows
from tests.conftest import LAPP, ROOT, TASKS

pytestmark = pytest.mark.e2e


def lapp(*args: str, cwd: Path = ROOT, columns: int = 200, **env: str) -> subprocess.CompletedProcess[str]:
    full = {k: v for k, v in os.environ.items() if k != "LAPP_TASKS_DIR"}  # only the folders a test names
    full.update(COLUMNS=str(columns), **env)
    return subprocess.run([LAPP, *args], cwd=cwd, capture_output=True, text=True, timeout=120, env=full)


# --- finding tasks --------------------------------------------------------------------------------


def test_a_misspelt_task_name_gets_a_suggestion() -> None:
    for argv in (["train", "plnae"], ["tasks", "show", "stiars"]):
        out = lapp(*argv)
        assert out.returncode == 2 and "Traceback" not in out.stderr
        assert "did you mean " + ("plane" if "plnae" in argv else "stairs") + "?" in out.stderr, out.stderr


def _local_tasks(tmp_path: Path) -> Path:
    local = tmp_path / "project" / "tasks"
    local.mkdir(parents=True)
    (local / "mine.toml").write_text(f'[task]\nname = "mine"\ndescription = "my own walk"\n'
                                     f'extends = "{TASKS / "plane.toml"}"\n')
    (local / "stairs.toml").write_text(f'[task]\nname = "stairs"\ndescription = "my stairs, not the shipped"\n'
                                       f'extends = "{TASKS / "stairs.toml"}"\n')
    return local.parent


def _rows(stdout: str) -> dict[str, list[str]]:
    rows = {}
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip("│┃ ").split("│")]
        if len(cells) == 5 and cells[0]:
            rows[cells[0]] = cells
    return rows


def test_tasks_list_shows_local_env_and_shipped_tasks_marked(tmp_path: Path) -> None:
    project = _local_tasks(tmp_path)
    extra = tmp_path / "more"
    extra.mkdir()
    (extra / "envtask.toml").write_text(f'[task]\nname = "envtask"\nextends = "{TASKS / "plane.toml"}"\n')
    out = lapp("tasks", "list", cwd=project, columns=250, LAPP_TASKS_DIR=str(extra))
    assert out.returncode == 0, out.stderr
    rows = _rows(out.stdout)
    assert rows["mine"][1] == "local" and rows["mine"][2] == str((project / "tasks" / "mine.toml").resolve())
    assert rows["envtask"][1] == "$LAPP_TASKS_DIR"
    assert rows["stairs"][1] == "local, shadows shipped" and rows["stairs"][3] == "stairs"
    assert rows["plane"][1] == "shipped" and rows["plane"][2] == str(TASKS.resolve() / "plane.toml")
    assert set(rows) >= {p.stem for p in TASKS.glob("*.toml")}
    # tasks show finds each name where tasks list says it is
    out = lapp("tasks", "show", "stairs", cwd=project)
    assert out.returncode == 0 and "my stairs, not the shipped" in out.stdout
    out = lapp("tasks", "show", "plane", cwd=project)
    assert out.returncode == 0 and out.stdout.startswith("plane")


def test_tasks_list_never_cuts_a_path_at_80_columns(tmp_path: Path) -> None:
    project = _local_tasks(tmp_path)
    out = lapp("tasks", "list", cwd=project, columns=80)
    assert out.returncode == 0, out.stderr
    assert "…" not in out.stdout
    assert max(len(line) for line in out.stdout.splitlines()) <= 80
    # the path column, read down: the local file's path whole, folded over lines
    lines = [line for line in out.stdout.splitlines() if line.startswith("│")]
    start = next(i for i, line in enumerate(lines) if line.split("│")[1].strip() == "mine")
    folded = ""
    for line in lines[start:]:
        if line.split("│")[1].strip() not in ("", "mine"):
            break
        folded += line.split("│")[3].strip()
    assert folded == str((project / "tasks" / "mine.toml").resolve())


def test_tasks_schema_keeps_every_description_at_80_columns() -> None:
    out = lapp("tasks", "schema", "sim.terrain", columns=80)
    assert out.returncode == 0, out.stderr
    assert max(len(line) for line in out.stdout.splitlines()) <= 80
    text = " ".join(out.stdout.split())
    for key, _, _, description in (r for r in schema_rows() if r[0].startswith("sim.terrain")):
        assert key in text
        for word in description.split():
            assert word in text, (key, word)


def test_tasks_schema_prints_plain_text() -> None:
    out = subprocess.run([LAPP, "tasks", "schema", "teacher.criteria"], capture_output=True, text=True,
                         env={"COLUMNS": "200", "PATH": ""})
    assert out.returncode == 0, out.stderr
    assert "teacher.criteria.NAME.gate_fallback" in out.stdout and "sim.dt" not in out.stdout
    assert "[teacher.criteria.NAME] tables" in out.stdout  # brackets shown, not taken as rich markup
    bad = subprocess.run([LAPP, "tasks", "schema", "nope"], capture_output=True, text=True)
    assert bad.returncode == 2 and "sections: eval, llm" in bad.stderr
