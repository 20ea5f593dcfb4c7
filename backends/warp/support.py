"""What the warp backend can simulate, checked without importing warp (cheap enough for validation)."""

from __future__ import annotations

import importlib.util
from typing import TYPE_CHECKING

from lapp_cli.spec import SpecError

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec

INSTALL = "pip install 'lapp-cli[warp]' (with a CUDA build of torch and warp-lang for a GPU)"


def check_supported(sim: SimSpec, file: str | None = None) -> None:
    """Raise ``SpecError`` (naming the key) for a sim section this backend cannot run."""
    if importlib.util.find_spec("mujoco_warp") is None or importlib.util.find_spec("warp") is None:
        raise SpecError(file, "sim.backend", f"backend 'warp' needs mujoco-warp and warp-lang: {INSTALL}")
    if sim.robot.startswith("menagerie:"):
        raise SpecError(file, "sim.robot", f"robot {sim.robot!r} is not supported on warp yet: it steps lapp's "
                        "compiled models (the legged family's and robot.mjcf or [[part]] robots); menagerie MJCF "
                        "robots run on mujoco")


__all__ = ["INSTALL", "check_supported"]
