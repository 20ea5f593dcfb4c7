"""Load a task and check every name it uses, each by its owner: the robot's family, the pair selectors, the
query rules, the backend the task names, the reward terms, the state variables, the metrics, the prompt
template and the labeller.  Each owner says what is wrong as ``SpecProblem``s; this module, at the top of the
layers that own names, turns them into one ``SpecError`` per problem against the file that holds the key.

``lapp_cli.spec`` reads and validates the tables (the schema) and imports nothing above it; adding a registry
means adding its ``problems`` here, not editing the loader.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import lapp_backends

from lapp_cli import labels, metrics, prompts, rewards, segments, state
from lapp_cli.plugins import load_task_plugins
from lapp_cli.predictor import queries
from lapp_cli.spec.errors import SpecError, SpecProblem
from lapp_cli.spec.loader import Loc, dotted_key, read_spec
from lapp_cli.spec.models import TaskSpec

TRUST_PLUGINS_ENV = "LAPP_TRUST_PLUGINS"


def load_task(path: str | Path, overrides: list[str] | None = None, *, from_run: bool = False) -> TaskSpec:
    """Parse, merge ``extends``, apply ``--set`` overrides, validate, check the names. Raises ``SpecError``
    (all problems).

    ``from_run``: ``path`` is a run folder's ``spec.toml``.  Run folders are shared and untrusted, so the
    Python plug-ins such a spec names are imported only when the user says so (``LAPP_TRUST_PLUGINS=1``)."""
    path = Path(path)
    loaded = read_spec(path, overrides)
    spec, problems = loaded.spec, list(loaded.problems)
    if spec.task.plugins:  # before the names are checked: plug-ins add reward terms, metrics, ...
        plugin_problems = _load_plugins(spec, path, from_run)
        if plugin_problems:  # the names they would have defined cannot be checked: say only what failed
            raise SpecError.many([*problems, *plugin_problems])
    problems += name_problems(spec, path, loaded.where)
    if problems:
        raise SpecError.many(problems)
    return spec


def name_problems(spec: TaskSpec, file: Path | str, where: Callable[[Loc], str] | None = None) -> list[SpecError]:
    """Every problem of the names pydantic cannot check, one ``SpecError`` each, against the file holding the
    key (``where``; ``file`` without it).  Problems of other files (a template's lines) come last."""
    where = where or (lambda loc: str(file))
    origin = where(("sim", "robot"))
    robot_file = Path(origin) if Path(origin).is_file() else Path(file)
    family, found = state.family_problems(spec, robot_file)
    found += segments.problems(spec)
    found += queries.problems(spec)
    found += lapp_backends.problems(spec.sim)
    found += rewards.problems(spec, family)
    found += state.problems(spec, family)
    found += metrics.problems(spec, family)
    found += prompts.problems(spec, family)
    found += labels.problems(spec)
    return [_error(p, where) for p in found if p.file is None] + [_error(p, where) for p in found if p.file]


def _error(problem: SpecProblem, where: Callable[[Loc], str]) -> SpecError:
    if problem.file is not None:
        return SpecError(problem.file, None, problem.message)
    return SpecError(where(problem.loc), dotted_key(problem.loc), problem.message)


def _load_plugins(spec: TaskSpec, path: Path, from_run: bool) -> list[SpecError]:
    if from_run and os.environ.get(TRUST_PLUGINS_ENV) != "1":
        return [SpecError(path, "task.plugins", f"this run's spec imports Python plug-ins "
                          f"({', '.join(spec.task.plugins)}); lapp runs no code named by a run folder "
                          f"unless you trust it: check the files, then set {TRUST_PLUGINS_ENV}=1")]
    try:  # absolute paths, so a run's saved spec finds them from anywhere (eval, resume)
        spec.task.plugins = [str(p) for p in load_task_plugins(spec.task.plugins, path)]
    except SpecError as exc:
        return [exc]
    return []


__all__ = ["TRUST_PLUGINS_ENV", "load_task", "name_problems"]
