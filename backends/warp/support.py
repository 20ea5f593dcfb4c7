"""What the warp backend can simulate, checked without importing warp (cheap enough for validation)."""

from __future__ import annotations

import importlib.util
from typing import TYPE_CHECKING

from lapp_backends.support import check_legged_robot

from lapp_cli.spec import SpecError

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec

SUPPORTED_TERRAINS = ("plane",)
INSTALL = "pip install 'lapp-cli[warp]' (with a CUDA build of torch and warp-lang for a GPU)"


def check_supported(sim: SimSpec, file: str | None = None) -> None:
    """Raise ``SpecError`` (naming the key) for a sim section this backend cannot run."""
    if importlib.util.find_spec("mujoco_warp") is None or importlib.util.find_spec("warp") is None:
        raise SpecError(file, "sim.backend", f"backend 'warp' needs mujoco-warp and warp-lang: {INSTALL}")
    if sim.terrain.type not in SUPPORTED_TERRAINS:
        raise SpecError(file, "sim.terrain.type", f"terrain {sim.terrain.type!r} is not supported on warp yet "
                        f"(supported: {', '.join(SUPPORTED_TERRAINS)}); use sim.backend = \"mujoco\"")
    rand = sim.randomization
    for key in ("friction", "restitution", "mass_scale", "added_mass"):
        if getattr(rand, key) is not None:
            raise SpecError(file, f"sim.randomization.{key}", "per-env model randomisation is not supported on "
                            "warp yet (pushes and spawn ranges are); use sim.backend = \"mujoco\"")
    check_legged_robot(sim, file, "warp yet", "it steps the legged family's compiled models")


__all__ = ["INSTALL", "SUPPORTED_TERRAINS", "check_supported"]
