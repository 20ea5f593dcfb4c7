"""Simulator backends, found by name through the ``lapp.simulators`` entry-point group: the built-ins (declared
in lapp's own pyproject.toml) and third-party ones alike.  A package adds a backend by declaring::

    [project.entry-points."lapp.simulators"]
    mysim = "mypkg.sim:MySimBackend"

What a backend can build is its ``check_supported(sim)`` (see ``base.Backend``), asked at load time for the
backend a task names.  A backend whose class is costly to import (torch, a simulator) may define the same
check as a function ``check_supported`` in the module its entry point names, beside a lazily loaded class:
validation then imports no simulator.  Nothing here imports a simulator or torch until a backend is built.
"""

from __future__ import annotations

import importlib
import importlib.metadata
from typing import TYPE_CHECKING, Any

from lapp_backends.base import Backend, StepResult

from lapp_cli.registry import close_match
from lapp_cli.spec.errors import SpecError, SpecProblem

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec

GROUP = "lapp.simulators"


def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=GROUP)}


def available() -> dict[str, str]:
    """Backend name -> 'module:attribute', as the installed packages declare them."""
    return {name: ep.value for name, ep in sorted(_entry_points().items())}


def load_backend_class(name: str) -> type[Any]:
    """Import and return the backend class registered as ``name``."""
    found = _entry_points()
    if name not in found:
        raise KeyError(f"unknown simulator backend {name!r}; installed: {', '.join(sorted(found))}")
    return found[name].load()


def problems(sim: SimSpec) -> list[SpecProblem]:
    """``sim.backend`` is installed, and what of ``sim`` it says it cannot build (its ``check_supported``)."""
    found = _entry_points()
    name = sim.backend
    if name not in found:
        return [SpecProblem(("sim", "backend"), f"unknown backend {name!r}{close_match(name, found)}; installed: "
                            f"{', '.join(sorted(found))}")]
    ep = found[name]
    check = getattr(importlib.import_module(ep.module), "check_supported", None)  # the light path, if declared
    if check is None:
        check = getattr(ep.load(), "check_supported", None)  # None: a backend written before the method
    return list(check(sim)) if check is not None else []


def refuse(found: list[SpecProblem]) -> None:
    """Raise what ``check_supported`` found (a backend built from a spec that was never validated)."""
    if found:
        raise SpecError.many([SpecError(None, ".".join(map(str, p.loc)) or None, p.message) for p in found])


__all__ = ["GROUP", "Backend", "StepResult", "available", "load_backend_class", "problems", "refuse"]
