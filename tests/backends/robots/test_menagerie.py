"""Reading a compiled MuJoCo model back into a robot description, and menagerie robots."""

from __future__ import annotations

import importlib.util

import mujoco
import numpy as np
import pytest
from lapp_backends.mujoco.model import build_mjcf
from lapp_backends.robots import load_robot
from lapp_backends.robots.menagerie import robot_from_model
from lapp_backends.terrain import build_terrain

from lapp_cli.spec.models import SimSpec


@pytest.mark.unit
def test_a_compiled_model_reads_back_into_the_same_description() -> None:
    robot, sim = load_robot(), SimSpec()
    model = mujoco.MjModel.from_xml_string(build_mjcf(robot, sim, build_terrain(sim.terrain)))
    back = robot_from_model(model, "go2")
    assert [b.name for b in back.bodies] == [b.name for b in robot.bodies]
    assert back.feet == robot.feet and back.joint_names == robot.joint_names
    for mine, theirs in zip(robot.bodies, back.bodies, strict=True):
        assert np.allclose(mine.pos, theirs.pos) and theirs.mass == pytest.approx(mine.mass)
        assert np.allclose(mine.inertia, theirs.inertia)
        assert np.allclose(np.abs(np.dot(mine.inertial_quat, theirs.inertial_quat)), 1.0, atol=1e-6)
        assert [g.name for g in mine.geoms] == [g.name for g in theirs.geoms]
        for g, h in zip(mine.geoms, theirs.geoms, strict=True):
            assert g.type == h.type and np.allclose(g.size, h.size) and np.allclose(g.pos, h.pos)
            assert g.contact.condim == h.contact.condim and np.allclose(g.contact.solimp, h.contact.solimp)
        if mine.joint is not None and mine.joint.type == "hinge":
            assert theirs.joint is not None and theirs.joint.torque_limit == pytest.approx(mine.joint.torque_limit)
            assert np.allclose(theirs.joint.range, mine.joint.range)


@pytest.mark.integration
def test_menagerie_robot_needs_its_package() -> None:
    from lapp_backends.mujoco import MujocoBackend

    sim = SimSpec(num_envs=1, robot="menagerie:unitree_go2")
    if importlib.util.find_spec("mujoco_menagerie") is None:
        with pytest.raises(RuntimeError, match="mujoco-menagerie"):
            MujocoBackend(sim)
    else:
        assert MujocoBackend(sim).num_actions == 12
