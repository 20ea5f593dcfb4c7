"""MuJoCo Warp backend: the MuJoCo backend's compiled model and named state, stepped by ``mujoco_warp``.

``WarpBackend`` is imported on first use, so ``backends.warp.support`` (what the backend can simulate and
whether warp is installed) stays importable without warp, e.g. for spec validation.
"""

from __future__ import annotations

from typing import Any

from lapp_backends.warp.support import check_supported  # the light path of ``lapp_backends.problems``

__all__ = ["WarpBackend", "check_supported"]


def __getattr__(name: str) -> Any:
    if name == "WarpBackend":
        from lapp_backends.warp.backend import WarpBackend  # why: torch, mujoco and warp load with the class

        return WarpBackend
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
