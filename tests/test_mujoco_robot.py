"""The robot description: the file's numbers, the generated MJCF, and reading a compiled model back."""

from __future__ import annotations

import importlib.util

import mujoco
import numpy as np
import pytest
from lapp_backends.mujoco.model import build_mjcf, restitution_solref
from lapp_backends.robots import load_robot
from lapp_backends.robots.menagerie import robot_from_model
from lapp_backends.terrain import build_terrain

from lapp_cli.spec.models import SimSpec
from lapp_cli.state import schema_for


def test_go2_file_has_the_facts() -> None:
    robot = load_robot("go2")
    assert robot.joint_names == tuple(f"{j}_joint" for j in schema_for("go2")["joint_pos"].labels)
    assert robot.total_mass == pytest.approx(6.921 + 4 * (0.678 + 1.152 + 0.241352))
    limits = [j.torque_limit for j in robot.actuated_joints]
    assert limits == [23.7, 23.7, 45.43] * 4
    assert all(j.damping == 0 and j.frictionloss == 0 and j.armature == 0.01 for j in robot.actuated_joints)
    foot = robot.geom("FL_foot")
    assert foot.is_foot and foot.size == (0.022,) and foot.contact.condim == 3
    assert foot.contact.solimp == (0.9, 0.95, 0.001) and foot.contact.solref == (0.02, 1.0)
    assert foot.contact.friction[0] == 1.0
    assert robot.body("RL_thigh").joint.range == (-0.5236, 4.5379)  # type: ignore[union-attr]


def test_mjcf_compiles_with_the_description() -> None:
    robot, sim = load_robot(), SimSpec(control={"kp": 25.0, "kd": 0.7})
    model = mujoco.MjModel.from_xml_string(build_mjcf(robot, sim, build_terrain(sim.terrain)))
    assert model.nu == 12 and model.nq == 19 and model.opt.timestep == sim.dt
    assert model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL and model.opt.impratio == sim.solver.impratio
    assert np.allclose(model.actuator_gainprm[:, 0], 25.0) and np.allclose(model.actuator_biasprm[:, 2], -0.7)
    assert np.allclose(np.abs(model.actuator_forcerange[:, 1]), [23.7, 23.7, 45.43] * 4)
    assert model.body_mass.sum() == pytest.approx(robot.total_mass)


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


def test_menagerie_robot_needs_its_package() -> None:
    from lapp_backends.mujoco import MujocoBackend

    sim = SimSpec(num_envs=1, robot="menagerie:unitree_go2")
    if importlib.util.find_spec("mujoco_menagerie") is None:
        with pytest.raises(RuntimeError, match="mujoco-menagerie"):
            MujocoBackend(sim)
    else:
        assert MujocoBackend(sim).num_actions == 12


def test_restitution_zero_keeps_the_robot_contact() -> None:
    robot = load_robot()
    foot = robot.foot_contact
    assert np.array_equal(restitution_solref(0.0, foot.solref, foot.solimp), foot.solref)
    direct = restitution_solref(np.array([[0.5], [0.9]]), foot.solref, foot.solimp)
    assert direct.shape == (2, 1, 2) and (direct < 0).all()  # MuJoCo's (-stiffness, -damping) form
    assert direct[0, 0, 0] == direct[1, 0, 0] and direct[1, 0, 1] > direct[0, 0, 1]  # less damping
