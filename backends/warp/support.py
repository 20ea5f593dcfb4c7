"""What the warp backend can simulate, checked without importing warp (cheap enough for validation)."""

from __future__ import annotations

import importlib.util
from typing import TYPE_CHECKING

from lapp_cli.spec.errors import SpecProblem

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec

INSTALL = "pip install 'lapp-cli[warp]' (with a CUDA build of torch and warp-lang for a GPU)"


def check_supported(sim: SimSpec) -> list[SpecProblem]:
    """What of ``sim`` this backend cannot run (or that warp is not installed), one problem per key."""
    if importlib.util.find_spec("mujoco_warp") is None or importlib.util.find_spec("warp") is None:
        return [SpecProblem(("sim", "backend"), f"backend 'warp' needs mujoco-warp and warp-lang: {INSTALL}")]
    if sim.robot.startswith("menagerie:"):
        return [SpecProblem(("sim", "robot"), f"robot {sim.robot!r} is not supported on warp yet: it steps lapp's "
                            "compiled models (the legged family's and robot.mjcf or [[part]] robots); menagerie "
                            "MJCF robots run on mujoco")]
    return []


__all__ = ["INSTALL", "check_supported"]
