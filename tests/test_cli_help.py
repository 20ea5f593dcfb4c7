"""The CLI as a demanding Typer/Click user reads it: help pages, task lookup, which flag an error blames."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest
import typer.main
from typer.testing import CliRunner

from lapp_cli.cli import app
from lapp_cli.spec.models import schema_rows

from .conftest import LAPP, ROOT, TASKS

# What Typer prints for a parameter's Python type, and its `{run}` for a required argument in the usage line
PYTHON_TYPE = re.compile(r"<(?:str|int|float|bool|path|list\[[^>]*\]|tuple\[[^>]*\]|dict\[[^>]*\]|datetime|"
                         r"[a-z]+ range)>", re.IGNORECASE)
BRACED = re.compile(r"\{[A-Za-z_]+\}")


def lapp(*args: str, cwd: Path = ROOT, columns: int = 200, **env: str) -> subprocess.CompletedProcess[str]:
    full = {k: v for k, v in os.environ.items() if k != "LAPP_TASKS_DIR"}  # only the folders a test names
    full.update(COLUMNS=str(columns), **env)
    return subprocess.run([LAPP, *args], cwd=cwd, capture_output=True, text=True, timeout=120, env=full)


def command_paths() -> list[list[str]]:
    """Every command and subcommand of `lapp`, as argv prefixes (the root is [])."""
    paths: list[list[str]] = []

    def walk(command: object, prefix: list[str]) -> None:
        paths.append(prefix)
        for name, sub in sorted(getattr(command, "commands", {}).items()):
            walk(sub, [*prefix, name])

    walk(typer.main.get_command(app), [])
    return paths


def help_page(*argv: str) -> str:
    result = CliRunner().invoke(app, list(argv), env={"COLUMNS": "100"}, catch_exceptions=False)
    assert result.exit_code == 0, (argv, result.output)
    return result.output


def test_every_help_page_names_values_in_words_and_answers_to_dash_h() -> None:
    paths = command_paths()
    assert ["tasks", "schema"] in paths and ["eval"] in paths and len(paths) > 12
    for path in paths:
        page = help_page(*path, "--help")
        assert "Usage: lapp" in page, path
        assert not PYTHON_TYPE.search(page), (path, PYTHON_TYPE.search(page))
        usage = next(line for line in page.splitlines() if "Usage:" in line)
        assert not BRACED.search(usage), (path, usage)
        assert help_page(*path, "-h") == page, path  # -h is --help everywhere, the root included


def test_help_shows_click_metavars_and_where_defaults_come_from() -> None:
    train = help_page("train", "--help")
    assert "Usage: lapp train [OPTIONS] [TASK]" in train
    for flag, word in (("--seed", "N"), ("--num-envs", "N"), ("--iterations", "N"), ("--set", "KEY=VALUE"),
                       ("--run-dir", "DIR"), ("--resume", "RUN"), ("--llm", "LABELLER")):
        assert re.search(rf"{flag}\s+{re.escape(word)}\s", train), flag
    assert "default: the task's train.iterations" in train and "default: the task's sim.num_envs" in train
    assert re.search(r"--no-preference\s+PPO baseline", train)  # a flag takes no value: nothing between
    assert "Usage: lapp eval [OPTIONS] RUN" in help_page("eval", "--help")
    assert "Usage: lapp compare [OPTIONS] RUN..." in help_page("compare", "--help")
    assert "Usage: lapp tasks validate [OPTIONS] FILE..." in help_page("tasks", "validate", "--help")
    fit = help_page("fit", "--help")
    assert "[preference] section" in fit  # shown, not eaten as rich markup
    out = lapp("-h")
    assert out.returncode == 0 and "Usage: lapp" in out.stdout, out.stderr
    out = lapp("eval")
    assert out.returncode == 2 and "Missing argument 'RUN'" in out.stderr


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


# --- errors name the flag the user typed ----------------------------------------------------------


@pytest.mark.parametrize(("args", "flag"), [
    (["--num-envs", "-5"], "--num-envs"), (["--seed", "-1"], "--seed"), (["--iterations", "0"], "--iterations"),
    (["--llm", "nosuch"], "--llm"), (["--device", "tpu"], "--device"),
    (["--init-from", "{tmp}/nowhere"], "--init-from"), (["--run-dir", "{tmp}/afile"], "--run-dir"),
])
def test_a_bad_train_flag_is_named_in_its_error(tmp_path: Path, args: list[str], flag: str) -> None:
    (tmp_path / "afile").write_text("a file, not a folder")
    runs = ["--run-dir", str(tmp_path / "runs")] if flag != "--run-dir" else []
    out = lapp("train", "plane", *runs, *[a.format(tmp=tmp_path) for a in args], cwd=tmp_path)
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert out.returncode == 2 and len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert flag in lines[0] and "--set" not in lines[0], lines[0]
    assert not (tmp_path / "runs").exists()


def test_flag_and_set_errors_each_name_what_was_typed(tmp_path: Path) -> None:
    out = lapp("train", "plane", "--iterations", "0", "--set", "train.iterations=3", cwd=tmp_path)
    assert out.returncode == 2 and "error: --iterations: train.iterations:" in out.stderr  # the flag wins
    out = lapp("train", "plane", "--set", "sim.num_envs=-3", "--iterations", "2", cwd=tmp_path)
    assert out.returncode == 2 and "error: --set: sim.num_envs:" in out.stderr
    out = lapp("label", "plane", "--llm", "nosuch", "--dry-run", cwd=tmp_path)
    assert out.returncode == 2 and "error: --llm: llm.labeller:" in out.stderr
