"""What the PyBullet backend can simulate, checked without importing PyBullet (cheap enough for validation)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from lapp_backends.support import check_legged_robot

from lapp_cli.spec import SpecError

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec

SUPPORTED_TERRAINS = ("plane", "stairs", "obstacles", "slope", "wave")


def check_supported(sim: SimSpec, file: str | None = None) -> None:
    """Raise ``SpecError`` (naming the key) for a sim section this backend cannot run."""
    if sim.terrain.type not in SUPPORTED_TERRAINS:
        raise SpecError(file, "sim.terrain.type", f"terrain {sim.terrain.type!r} is not supported on pybullet "
                        f"(supported: {', '.join(SUPPORTED_TERRAINS)})")
    check_legged_robot(sim, file, "pybullet", "it builds legged robots from their bodies")


__all__ = ["SUPPORTED_TERRAINS", "check_supported"]
