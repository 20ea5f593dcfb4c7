"""What every non-MuJoCo backend refuses the same way: robots it cannot build (checked without a simulator)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from lapp_cli.spec import SpecError

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec


def check_legged_robot(sim: SimSpec, file: str | None, backend: str, builds: str) -> None:
    """Raise ``SpecError`` on ``sim.robot`` unless it is a legged robot given by its description: ``backend``
    (e.g. "pybullet", "warp yet") builds only those, as ``builds`` says.  A robot that cannot be read at all is
    reported by the task loader itself."""
    from lapp_backends.robots import resolve_robot

    refused = f"robot {sim.robot!r} is not supported on {backend}: {builds}"
    if sim.robot.startswith("menagerie:"):
        raise SpecError(file, "sim.robot", f"{refused}; menagerie MJCF robots run on mujoco")
    try:
        robot = resolve_robot(sim.robot)
    except (FileNotFoundError, ValueError, KeyError):
        return
    if robot.mjcf is not None or robot.parts or robot.family != "legged":
        raise SpecError(file, "sim.robot", f"{refused}; a robot given as robot.mjcf or [[part]] tables runs on "
                        "mujoco")


__all__ = ["check_legged_robot"]
