"""The CLI's help pages as a demanding Typer/Click user reads them, and which flag an error blames."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest
import typer.main
from typer.testing import CliRunner

from lapp_cli.cli import app
from tests.conftest import LAPP, ROOT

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


@pytest.mark.unit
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


@pytest.mark.e2e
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


# --- errors name the flag the user typed ----------------------------------------------------------


@pytest.mark.e2e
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


@pytest.mark.e2e
def test_flag_and_set_errors_each_name_what_was_typed(tmp_path: Path) -> None:
    out = lapp("train", "plane", "--iterations", "0", "--set", "train.iterations=3", cwd=tmp_path)
    assert out.returncode == 2 and "error: --iterations: train.iterations:" in out.stderr  # the flag wins
    out = lapp("train", "plane", "--set", "sim.num_envs=-3", "--iterations", "2", cwd=tmp_path)
    assert out.returncode == 2 and "error: --set: sim.num_envs:" in out.stderr
    out = lapp("label", "plane", "--llm", "nosuch", "--dry-run", cwd=tmp_path)
    assert out.returncode == 2 and "error: --llm: llm.labeller:" in out.stderr
