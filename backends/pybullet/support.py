"""What the PyBullet backend can simulate, checked without importing PyBullet (cheap enough for validation)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from lapp_cli.spec import SpecError

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec

SUPPORTED_TERRAINS = ("plane", "stairs", "obstacles", "slope", "wave")


def check_supported(sim: SimSpec, file: str | None = None) -> None:
    """Raise ``SpecError`` (naming the key) for a sim section this backend cannot run."""
    if sim.terrain.type not in SUPPORTED_TERRAINS:
        raise SpecError(file, "sim.terrain.type", f"terrain {sim.terrain.type!r} is not supported on pybullet "
                        f"(supported: {', '.join(SUPPORTED_TERRAINS)})")
    if sim.robot.startswith("menagerie:"):
        raise SpecError(file, "sim.robot", f"robot {sim.robot!r} is not supported on pybullet: menagerie models "
                        "are MJCF files; use a robot description from lapp_backends/robots (e.g. 'go2')")
    if sim.robot.endswith(".toml"):
        from lapp_backends.robots import load_robot

        robot = load_robot(sim.robot)
        if robot.mjcf is not None or robot.family != "legged":
            raise SpecError(file, "sim.robot", f"robot {robot.name!r} is not supported on pybullet: it builds "
                            "legged robots from their bodies; a robot given as robot.mjcf or [[part]] tables runs "
                            "on mujoco")


__all__ = ["SUPPORTED_TERRAINS", "check_supported"]
