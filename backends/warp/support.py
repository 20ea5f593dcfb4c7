"""What the warp backend can simulate, checked without importing warp (cheap enough for validation)."""

from __future__ import annotations

import importlib.util
from typing import TYPE_CHECKING

from lapp_backends.support import check_legged_robot

from lapp_cli.spec import SpecError

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec

INSTALL = "pip install 'lapp-cli[warp]' (with a CUDA build of torch and warp-lang for a GPU)"


def check_supported(sim: SimSpec, file: str | None = None) -> None:
    """Raise ``SpecError`` (naming the key) for a sim section this backend cannot run."""
    if importlib.util.find_spec("mujoco_warp") is None or importlib.util.find_spec("warp") is None:
        raise SpecError(file, "sim.backend", f"backend 'warp' needs mujoco-warp and warp-lang: {INSTALL}")
    check_legged_robot(sim, file, "warp yet", "it steps the legged family's compiled models")


__all__ = ["INSTALL", "check_supported"]
