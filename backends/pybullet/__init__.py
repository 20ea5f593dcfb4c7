"""PyBullet simulator backend: a URDF generated from the robot description, the same terrains, named state.

``PybulletBackend`` is imported on first use, so ``backends.pybullet.support`` (what the backend can
simulate) stays importable without PyBullet, e.g. for spec validation.
"""

from __future__ import annotations

from typing import Any

from lapp_backends.pybullet.support import check_supported  # the light path of ``lapp_backends.problems``

__all__ = ["PybulletBackend", "check_supported"]


def __getattr__(name: str) -> Any:
    if name == "PybulletBackend":
        from lapp_backends.pybullet.backend import PybulletBackend  # why: torch and pybullet load with the class

        return PybulletBackend
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
