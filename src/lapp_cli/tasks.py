"""Finding task files by name or path."""

from __future__ import annotations

import os
from pathlib import Path

from lapp_cli.spec.errors import SpecError


def shipped_dir() -> Path:
    """The folder holding the shipped ``tasks/`` and ``prompts/``: ``lapp_cli/data`` in an installed wheel
    (pyproject.toml maps the top-level folders there), else the root of the source checkout (editable installs)."""
    here = Path(__file__).resolve().parent
    installed = here / "data"
    if (installed / "tasks").is_dir():
        return installed
    return here.parents[1]


def task_dirs() -> list[Path]:
    """Where task names are looked up: $LAPP_TASKS_DIR, ./tasks, then the shipped tasks (``shipped_dir()``)."""
    dirs = []
    if os.environ.get("LAPP_TASKS_DIR"):
        dirs.append(Path(os.environ["LAPP_TASKS_DIR"]))
    dirs.append(Path.cwd() / "tasks")
    dirs.append(shipped_dir() / "tasks")
    seen: list[Path] = []
    for d in dirs:
        if d.is_dir() and d.resolve() not in seen:
            seen.append(d.resolve())
    return seen


def list_tasks() -> list[Path]:
    for d in task_dirs():
        files = sorted(d.glob("*.toml"))
        if files:
            return files
    return []


def resolve_task(name_or_path: str) -> Path:
    """A path to an existing file, or a task name such as ``plane`` found in the task folders."""
    from lapp_cli.spec.loader import is_file

    try:
        path = Path(name_or_path).expanduser()
    except RuntimeError:  # ~user that does not exist
        path = Path(name_or_path)
    if is_file(path):
        return path
    if _is_dir(path):  # `lapp tasks show tasks/`: say so rather than "no such task"
        raise SpecError(path, None, "is a folder; expected a task file (.toml) or a task name")
    if path.suffix != ".toml" and os.sep not in name_or_path:
        for d in task_dirs():
            if is_file(d / f"{name_or_path}.toml"):
                return d / f"{name_or_path}.toml"
    known = ", ".join(p.stem for p in list_tasks()) or "none found"
    raise SpecError(name_or_path, None, f"no such task file or task name (known tasks: {known})")


def _is_dir(path: Path) -> bool:
    try:
        return path.is_dir()
    except (OSError, ValueError):  # a name the OS rejects
        return False
