"""The URDF PyBullet loads, generated from the robot description."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pybullet as p
import pytest
import torch
from lapp_backends.pybullet import PybulletBackend
from lapp_backends.pybullet.urdf import build_urdf, quat_to_rpy
from lapp_backends.robots import load_robot

from lapp_cli.spec.models import SimSpec

torch.set_num_threads(1)


def client_and_body(backend: PybulletBackend, env: int) -> tuple[int, int]:
    return backend.clients[backend.client_of[env]], int(backend.bodies[env])


# ---------------------------------------------------------------- the generated URDF
@pytest.mark.integration
def test_urdf_is_generated_from_the_robot_description() -> None:
    robot = load_robot()
    root = ET.fromstring(build_urdf(robot))
    links = {link.get("name"): link for link in root.iter("link")}
    assert set(links) == {b.name for b in robot.bodies} | set(robot.feet)
    assert not list(root.iter("mesh"))  # primitives only
    for body in robot.bodies:
        mass = float(links[body.name].find("inertial/mass").get("value"))
        assert mass == pytest.approx(body.mass)
    joints = {j.get("name"): j for j in root.iter("joint") if j.get("type") == "revolute"}
    assert list(joints) == list(robot.joint_names)
    for joint in robot.actuated_joints:
        limit = joints[joint.name].find("limit")
        assert float(limit.get("lower")) == joint.range[0] and float(limit.get("effort")) == joint.torque_limit
    # the sliding friction and sizes PyBullet loads are the description's
    backend = PybulletBackend(SimSpec(num_envs=1))
    cid, body = client_and_body(backend, 0)
    base = p.getCollisionShapeData(body, -1, physicsClientId=cid)
    assert [shape[2] for shape in base] == [p.GEOM_BOX, p.GEOM_CYLINDER, p.GEOM_SPHERE]  # implicit cylinder
    assert np.allclose(base[0][3], 2 * np.array(robot.body("base").geoms[0].size))
    assert np.allclose(base[1][3][:2], (0.09, 0.05))  # length, radius
    foot = p.getCollisionShapeData(body, backend.layout.feet[0], physicsClientId=cid)[0]
    assert foot[2] == p.GEOM_SPHERE and foot[3][0] == pytest.approx(robot.foot_radius(robot.feet[0]))
    masses = [p.getDynamicsInfo(body, link, physicsClientId=cid)[0] for link in range(-1, backend.layout.num_links)]
    assert sum(masses) == pytest.approx(robot.total_mass)
    backend.close()


@pytest.mark.unit
@pytest.mark.parametrize("quat", [(1, 0, 0, 0), (0.707107, 0, 0.707107, 0), (0.994493, 0, -0.104807, 0),
                                  (0.829533, 0.0847635, -0.0200632, 0.551623), (0.5, 0.5, -0.5, 0.5),
                                  (0.706223, 0.035341, 0.706223, -0.035341)])  # pitch 90 deg with roll and yaw
def test_quaternions_become_the_same_rotation_in_urdf_rpy(quat: tuple[float, ...]) -> None:
    roll, pitch, yaw = quat_to_rpy(quat)
    w, x, y, z = np.asarray(quat) / np.linalg.norm(quat)
    expected = p.getMatrixFromQuaternion([x, y, z, w])
    assert np.allclose(p.getMatrixFromQuaternion(p.getQuaternionFromEuler([roll, pitch, yaw])), expected, atol=1e-6)
