"""Finding task files by name or path.

One lookup serves ``lapp tasks list``, ``tasks show``, ``train`` and the rest: a task name is the stem of a
``.toml`` file in the task folders, searched in order ($LAPP_TASKS_DIR, ./tasks, the shipped tasks); a
name found in an earlier folder shadows the same name further down.
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from lapp_cli.spec.errors import SpecError

LOCAL = "local"
SHIPPED = "shipped"


def shipped_dir() -> Path:
    """The folder holding the shipped ``tasks/`` and ``prompts/``: ``lapp_cli/data`` in an installed wheel
    (pyproject.toml maps the top-level folders there), else the root of the source checkout (editable installs)."""
    here = Path(__file__).resolve().parent
    installed = here / "data"
    if (installed / "tasks").is_dir():
        return installed
    return here.parents[1]


def lookup_sources(env_var: str, folder: str) -> list[tuple[str, Path]]:
    """The folders named ``folder`` that exist, in lookup order, each with where it comes from ($``env_var``,
    local (./``folder``) or shipped).  A folder named twice counts once; the shipped folder is "shipped" even
    when it is also the local one (in the source checkout)."""
    candidates = []
    if os.environ.get(env_var):
        candidates.append((f"${env_var}", Path(os.environ[env_var])))
    candidates.append((LOCAL, Path.cwd() / folder))
    shipped = (shipped_dir() / folder).resolve()
    candidates.append((SHIPPED, shipped))
    out: list[tuple[str, Path]] = []
    for source, candidate in candidates:
        if not _is_dir(candidate):
            continue
        resolved = candidate.resolve()
        if resolved in [f for _, f in out]:
            continue
        out.append((SHIPPED if resolved == shipped else source, resolved))
    return out


def task_sources() -> list[tuple[str, Path]]:
    """The task folders that exist, in lookup order: $LAPP_TASKS_DIR, ./tasks, then the shipped tasks."""
    return lookup_sources("LAPP_TASKS_DIR", "tasks")


def task_dirs() -> list[Path]:
    """Where task names are looked up: $LAPP_TASKS_DIR, ./tasks, then the shipped tasks (``shipped_dir()``)."""
    return [folder for _, folder in task_sources()]


@dataclass(frozen=True)
class Found:
    """A name and the file or folder it resolves to; ``shadows``: the sources of same-named ones it hides."""

    name: str
    path: Path
    source: str
    shadows: tuple[str, ...] = ()


TaskFile = Found


def find_named(sources: list[tuple[str, Path]], items: Callable[[Path], Iterable[tuple[str, Path]]]
               ) -> dict[str, Found]:
    """Every name that ``items(folder)`` yields in ``sources``, resolved to the first folder's, sorted by name."""
    found: dict[str, Found] = {}
    for source, folder in sources:
        for name, path in items(folder):
            if name not in found:
                found[name] = Found(name, path, source)
            else:
                first = found[name]
                found[name] = Found(first.name, first.path, first.source, (*first.shadows, source))
    return dict(sorted(found.items()))


def find_tasks() -> dict[str, Found]:
    """Every task name in the task folders and the file it resolves to, sorted by name."""
    return find_named(task_sources(), lambda folder: ((p.stem, p) for p in sorted(folder.glob("*.toml"))))


def list_tasks() -> list[Path]:
    """The file of every task name (``find_tasks``)."""
    return [task.path for task in find_tasks().values()]


def resolve_task(name_or_path: str) -> Path:
    """A path to an existing file, or a task name such as ``plane`` found in the task folders."""
    try:
        path = Path(name_or_path).expanduser()
    except RuntimeError:  # ~user that does not exist
        path = Path(name_or_path)
    if is_file(path):
        return path
    if _is_dir(path):  # `lapp tasks show tasks/`: say so rather than "no such task"
        raise SpecError(path, None, "is a folder; expected a task file (.toml) or a task name")
    tasks = find_tasks()
    if path.suffix != ".toml" and os.sep not in name_or_path and name_or_path in tasks:
        return tasks[name_or_path].path
    close = difflib.get_close_matches(Path(name_or_path).stem, list(tasks), n=1, cutoff=0.6)
    hint = f"did you mean {close[0]}? " if close else ""
    known = ", ".join(tasks) or "none found"
    raise SpecError(name_or_path, None, f"no such task file or task name; {hint}(known tasks: {known}; "
                    "see lapp tasks list)")


def is_file(path: Path) -> bool:
    """``path.is_file()``, False for a name the OS rejects (too long, a NUL) instead of raising."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def _is_dir(path: Path) -> bool:
    try:
        return path.is_dir()
    except (OSError, ValueError):  # a name the OS rejects
        return False
