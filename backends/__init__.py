"""Simulator backends, found by name through the ``lapp.simulators`` entry-point group.

A third-party package adds a backend by declaring, in its own pyproject.toml::

    [project.entry-points."lapp.simulators"]
    mysim = "mypkg.sim:MySimBackend"

Nothing here imports a simulator or torch until a backend is actually requested.
"""

from __future__ import annotations

import importlib.metadata
from typing import Any

from lapp_backends.base import Backend, StepResult

GROUP = "lapp.simulators"
_BUILTIN = {"mujoco": "lapp_backends.mujoco:MujocoBackend", "pybullet": "lapp_backends.pybullet:PybulletBackend",
            "warp": "lapp_backends.warp:WarpBackend"}


def available() -> dict[str, str]:
    """Backend name -> 'module:attribute', built-ins first, entry points may add or override."""
    found = dict(_BUILTIN)
    for ep in importlib.metadata.entry_points(group=GROUP):
        found[ep.name] = ep.value
    return found


def load_backend_class(name: str) -> type[Any]:
    """Import and return the backend class registered as ``name``."""
    targets = available()
    if name not in targets:
        raise KeyError(f"unknown simulator backend {name!r}; installed: {', '.join(sorted(targets))}")
    module_name, _, attr = targets[name].partition(":")
    module = importlib.import_module(module_name)
    return getattr(module, attr) if attr else module


__all__ = ["GROUP", "Backend", "StepResult", "available", "load_backend_class"]
