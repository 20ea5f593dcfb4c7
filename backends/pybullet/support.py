"""What the PyBullet backend can simulate, checked without importing PyBullet (cheap enough for validation)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from lapp_backends.support import legged_robot_problems

from lapp_cli.spec.errors import SpecProblem

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec

SUPPORTED_TERRAINS = ("plane", "stairs", "obstacles", "slope", "wave")


def check_supported(sim: SimSpec) -> list[SpecProblem]:
    """What of ``sim`` this backend cannot run, one problem per key."""
    if sim.terrain.type not in SUPPORTED_TERRAINS:
        return [SpecProblem(("sim", "terrain", "type"), f"terrain {sim.terrain.type!r} is not supported on "
                            f"pybullet (supported: {', '.join(SUPPORTED_TERRAINS)})")]
    return legged_robot_problems(sim, "pybullet", "it builds legged robots from their bodies")


__all__ = ["SUPPORTED_TERRAINS", "check_supported"]
