"""What every non-MuJoCo backend refuses the same way: robots it cannot build (checked without a simulator)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from lapp_backends.robots import resolve_robot

from lapp_cli.spec.errors import SpecProblem

if TYPE_CHECKING:
    from lapp_cli.spec.models import SimSpec


def legged_robot_problems(sim: SimSpec, backend: str, builds: str) -> list[SpecProblem]:
    """A problem with ``sim.robot`` unless it is a legged robot given by its description: ``backend`` (e.g.
    "pybullet", "warp yet") builds only those, as ``builds`` says.  A robot that cannot be read at all is
    reported by the robot's family check."""
    refused = f"robot {sim.robot!r} is not supported on {backend}: {builds}"
    if sim.robot.startswith("menagerie:"):
        return [SpecProblem(("sim", "robot"), f"{refused}; menagerie MJCF robots run on mujoco")]
    try:
        robot = resolve_robot(sim.robot)
    except (FileNotFoundError, ValueError, KeyError):
        return []
    if robot.mjcf is not None or robot.parts or robot.family != "legged":
        return [SpecProblem(("sim", "robot"), f"{refused}; a robot given as robot.mjcf or [[part]] tables runs on "
                            "mujoco")]
    return []


__all__ = ["legged_robot_problems"]
