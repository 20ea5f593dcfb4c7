"""MuJoCo simulator backend: our own Go2 MJCF, terrains, batched stepping, the named state.

``MujocoBackend`` is imported on first use, so validating a task (``check_supported``) imports no simulator.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from lapp_cli.spec.errors import SpecProblem

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec

__all__ = ["MujocoBackend", "check_supported"]


def check_supported(sim: SimSpec) -> list[SpecProblem]:
    """Nothing: MuJoCo builds every robot, terrain and scene lapp describes."""
    return []


def __getattr__(name: str) -> Any:
    if name == "MujocoBackend":
        from lapp_backends.mujoco.backend import MujocoBackend  # why: torch and mujoco load with the class

        return MujocoBackend
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
