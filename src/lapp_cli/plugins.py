"""Plug-ins: reward terms, metrics, labellers and pair selectors defined outside lapp.

Two ways in, both registering into the same registries as the built-ins (``lapp_cli.registry``):

- an installed package declares entry points, imported the first time a name is not among the built-ins
  (or a registry is listed)::

      [project.entry-points."lapp.metrics"]        # also lapp.reward_terms, lapp.labellers, lapp.pair_selectors
      gait = "mygait.metrics"                      # a module: importing it runs its @METRICS.register
      feet_air_ratio = "mygait.metrics:air_ratio"  # a plain function: registered under the entry point's name

- a task file lists Python files next to it: ``[task] plugins = ["my_terms.py"]`` (``load_task_plugins``).

A plug-in that fails to import, or that defines a name already defined, is a ``SpecError``: one line
naming the plug-in (and the other definition), exit 2.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import inspect
import re
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from lapp_cli.registry import DuplicateName, Registry, _loading
from lapp_cli.spec.errors import SpecError

_loaded_files: dict[Path, str] = {}  # resolved plug-in file -> module name: each file is imported once


def _why(exc: BaseException, file: Path | None = None) -> str:
    """What went wrong, in one line: a duplicate name as is, anything else as its type and first line (and
    the line of ``file`` where it happened)."""
    if isinstance(exc, DuplicateName):
        return str(exc)
    where = ""
    if isinstance(exc, SyntaxError) and exc.lineno:
        where = f" (line {exc.lineno})"
    elif file is not None:
        lines = [f.lineno for f in traceback.extract_tb(exc.__traceback__) if Path(f.filename) == file]
        where = f" (line {lines[-1]})" if lines else ""
    message = (str(exc).strip().splitlines() or [""])[0]
    return f"cannot import{where}: {type(exc).__name__}" + (f": {message}" if message else "")


def _adopt(registry: Registry, name: str, obj: Any, source: str) -> None:
    """A plain function named by an entry point joins ``registry`` as ``name``; its parameters with defaults
    are the entry's parameters, its ``requires`` attribute the state it reads."""
    if any(entry.fn is obj for _, entry in registry.items()):
        return  # already registered by a decorator when its module was imported
    if not callable(obj):
        raise TypeError(f"{obj!r} is neither a module nor a function")
    params = {p.name: p.default for p in inspect.signature(obj).parameters.values()
              if p.default is not inspect.Parameter.empty}
    _loading.append(source)
    try:
        registry.register(name, requires=tuple(getattr(obj, "requires", ())), **params)(obj)
    finally:
        _loading.pop()


def load_entry_points(registry: Registry) -> None:
    """Import every entry point of ``registry.group``; the first failure is a one-line ``SpecError``."""
    assert registry.group is not None
    for ep in importlib.metadata.entry_points(group=registry.group):
        dist = f", package {ep.dist.name} {ep.dist.version}" if ep.dist is not None else ""
        source = f"plug-in {ep.value} (entry point {ep.name!r} in {registry.group}{dist})"
        _loading.append(source)
        try:
            obj = ep.load()
            if ep.attr:
                _adopt(registry, ep.name, obj, source)
        except Exception as exc:  # a plug-in's bug of any kind is one line, not a traceback
            raise SpecError(None, None, f"{source}: {_why(exc)}") from None
        finally:
            _loading.pop()


def _module_name(path: Path) -> str:
    stem = re.sub(r"\W", "_", path.stem)
    return f"_lapp_plugin_{stem}_{hashlib.sha1(str(path).encode()).hexdigest()[:10]}"


def load_task_plugins(paths: Sequence[str], task_file: str | Path) -> list[Path]:
    """Import the Python files a task lists in ``task.plugins`` (found next to ``task_file``, as templates
    are), each once per process under a module name of its own; returns their absolute paths (for the
    resolved spec a run saves).  Problems: ``SpecError``, one line each."""
    task_file = Path(task_file)
    problems: list[SpecError] = []
    resolved: list[Path] = []
    for i, name in enumerate(paths):
        key = f"task.plugins[{i}]"
        # next to the task file only (or an absolute path, as a run's saved spec has): never a file found in
        # the cwd or lapp's own folders by accident
        found = Path(name).expanduser() if Path(name).expanduser().is_absolute() else task_file.parent / name
        if not found.is_file():
            problems.append(SpecError(task_file, key, f"plug-in file {name!r} not found next to the task file"))
            continue
        if found.suffix != ".py":
            problems.append(SpecError(task_file, key, f"expected a Python file (.py), got {name!r}"))
            continue
        path = found.resolve()
        resolved.append(path)
        if path in _loaded_files:
            continue
        module_name = _module_name(path)
        _loading.append(f"plug-in file {path}")
        try:
            spec = importlib.util.spec_from_file_location(module_name, path)
            assert spec is not None and spec.loader is not None
            module = importlib.util.module_from_spec(spec)
            sys.modules[module_name] = module
            spec.loader.exec_module(module)
        except Exception as exc:  # a plug-in's bug of any kind is one line, not a traceback
            sys.modules.pop(module_name, None)
            problems.append(SpecError(task_file, key, f"{name}: {_why(exc, path)}"))
            continue
        finally:
            _loading.pop()
        _loaded_files[path] = module_name
    if problems:
        raise SpecError.many(problems)
    return resolved


__all__ = ["load_entry_points", "load_task_plugins"]
