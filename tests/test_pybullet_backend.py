"""What is particular to the PyBullet backend: the generated URDF, contact parameters, clients, terrain.
Standing, stepping, resets, NaNs and the named state are tests/test_backend_conformance.py."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pybullet as p
import pytest
import torch
from lapp_backends.pybullet import PybulletBackend
from lapp_backends.pybullet.terrain import TERRAIN_GROUP
from lapp_backends.pybullet.urdf import build_urdf, quat_to_rpy
from lapp_backends.robots import load_robot

from lapp_cli.spec import SpecError
from lapp_cli.spec.models import SimSpec

torch.set_num_threads(1)
STILL_START = {"joint_pos_scale": (1.0, 1.0), "base_vel": 0.0}  # exactly the default pose, at rest


def client_and_body(backend: PybulletBackend, env: int) -> tuple[int, int]:
    return backend.clients[backend.client_of[env]], int(backend.bodies[env])


# ---------------------------------------------------------------- the generated URDF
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


@pytest.mark.parametrize("quat", [(1, 0, 0, 0), (0.707107, 0, 0.707107, 0), (0.994493, 0, -0.104807, 0),
                                  (0.829533, 0.0847635, -0.0200632, 0.551623), (0.5, 0.5, -0.5, 0.5),
                                  (0.706223, 0.035341, 0.706223, -0.035341)])  # pitch 90 deg with roll and yaw
def test_quaternions_become_the_same_rotation_in_urdf_rpy(quat: tuple[float, ...]) -> None:
    roll, pitch, yaw = quat_to_rpy(quat)
    w, x, y, z = np.asarray(quat) / np.linalg.norm(quat)
    expected = p.getMatrixFromQuaternion([x, y, z, w])
    assert np.allclose(p.getMatrixFromQuaternion(p.getQuaternionFromEuler([roll, pitch, yaw])), expected, atol=1e-6)


# ---------------------------------------------------------------- contact parameters
def _foot_rig(backend: PybulletBackend, mass: float, drop: float) -> tuple[int, int]:
    """A sphere with the robot's first foot's radius and the contact parameters the backend gave that foot,
    under a translating block of ``mass`` kg (it cannot roll), in the backend's own client (its terrain,
    solver and friction model)."""
    cid, body = client_and_body(backend, 0)
    foot = backend.layout.feet[0]
    info = p.getDynamicsInfo(body, foot, physicsClientId=cid)
    radius = backend.robot.foot_radius(backend.robot.feet[0])
    p.removeBody(body, physicsClientId=cid)  # the rig alone on the ground
    shape = p.createCollisionShape(p.GEOM_SPHERE, radius=radius, physicsClientId=cid)
    rig = p.createMultiBody(mass, shape, basePosition=[0.0, 0.0, radius + drop], physicsClientId=cid)
    p.changeDynamics(rig, -1, lateralFriction=info[1], restitution=info[5], linearDamping=0.0, angularDamping=0.0,
                     localInertiaDiagonal=[1e9] * 3, physicsClientId=cid)
    return cid, rig


@pytest.mark.parametrize("share", [0.25, 1.0])  # one foot's share of the weight, and all of it
def test_loaded_foot_does_not_slide_below_the_friction_limit(share: float) -> None:
    backend = PybulletBackend(SimSpec(num_envs=1))
    mass = share * backend.robot.total_mass
    mu = backend.robot.geom(backend.robot.feet[0]).contact.friction[0] * backend.sim.terrain.friction
    normal = mass * 9.81
    cid, rig = _foot_rig(backend, mass, drop=0.002)
    for fraction, sliding in ((0.3, False), (0.6, False), (0.9, False), (1.3, True)):
        p.resetBasePositionAndOrientation(rig, [0.0, 0.0, backend.robot.foot_radius(backend.robot.feet[0]) + 0.002],
                                          [0, 0, 0, 1], physicsClientId=cid)
        p.resetBaseVelocity(rig, [0, 0, 0], [0, 0, 0], physicsClientId=cid)
        for _ in range(100):  # settle
            p.stepSimulation(physicsClientId=cid)
        x0 = p.getBasePositionAndOrientation(rig, physicsClientId=cid)[0][0]
        for _ in range(200):  # 1 s of a sideways push
            pos = p.getBasePositionAndOrientation(rig, physicsClientId=cid)[0]
            p.applyExternalForce(rig, -1, [fraction * mu * normal, 0, 0], pos, p.WORLD_FRAME, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
        speed = p.getBasePositionAndOrientation(rig, physicsClientId=cid)[0][0] - x0  # over 1 s
        if sliding:
            assert speed > 0.5, f"held at {fraction} of mu N"
        else:
            assert abs(speed) < 0.01, f"slid {speed:.4f} m/s at {fraction} of mu N"
    backend.close()


@pytest.mark.parametrize("restitution", [0.0, 0.5, 0.8])
def test_ground_restitution_sets_the_bounce(restitution: float) -> None:
    backend = PybulletBackend(SimSpec(num_envs=1, terrain={"restitution": restitution}))
    drop = 0.1
    cid, rig = _foot_rig(backend, backend.robot.total_mass / 4, drop=drop)
    radius = backend.robot.foot_radius(backend.robot.feet[0])
    rebound, touched = 0.0, False
    for _ in range(round(0.6 / backend.sim.dt)):  # one bounce
        p.stepSimulation(physicsClientId=cid)
        touched |= any(c[9] > 0 for c in p.getContactPoints(bodyA=rig, physicsClientId=cid))
        if touched:
            rebound = max(rebound, p.getBasePositionAndOrientation(rig, physicsClientId=cid)[0][2] - radius)
    assert math.sqrt(rebound / drop) == pytest.approx(restitution, abs=0.1)
    backend.close()


def test_contact_parameters_follow_the_description_and_the_randomisation() -> None:
    sim = SimSpec(num_envs=4, terrain={"friction": 0.8, "restitution": 0.3},
                  randomization={"friction": (0.4, 0.5), "restitution": (0.6, 0.7)})
    robot = load_robot()
    foot_mu, body_mu = robot.foot_contact.friction[0], robot.body_contact.friction[0]
    fixed = PybulletBackend(sim.model_copy(update={"randomization": SimSpec().randomization}))
    cid, body = client_and_body(fixed, 0)
    info = p.getDynamicsInfo(body, fixed.layout.feet[0], physicsClientId=cid)
    assert info[1] == pytest.approx(foot_mu * 0.8) and info[5] == pytest.approx(0.3)
    thigh = p.getDynamicsInfo(body, fixed.layout.joints[1], physicsClientId=cid)
    assert thigh[1] == pytest.approx(max(body_mu, 0.8)) and thigh[5] == 0.0
    fixed.close()
    backend = PybulletBackend(sim)
    seen = set()
    for env in range(4):
        cid, body = client_and_body(backend, env)
        mu = backend.ground_friction[env]
        assert 0.4 <= mu <= 0.5 and 0.6 <= backend.restitution[env] <= 0.7
        info = p.getDynamicsInfo(body, backend.layout.feet[2], physicsClientId=cid)
        assert info[1] == pytest.approx(foot_mu * mu) and info[5] == pytest.approx(backend.restitution[env])
        assert p.getDynamicsInfo(body, -1, physicsClientId=cid)[1] == pytest.approx(max(body_mu, mu))
        seen.add(round(mu, 9))
    assert len(seen) == 4
    backend.close()


# ---------------------------------------------------------------- robots and clients
def test_six_robots_share_one_client_and_each_gets_its_own_masses() -> None:
    """The conformance suite's reset-isolation test runs six robots in one client: the independence it
    shows is not from separate worlds.  Each robot's simulated mass is its own randomisation draw."""
    sim = SimSpec(num_envs=6, randomization={"mass_scale": (0.8, 0.9), "added_mass": (1.0, 2.0)})
    backend = PybulletBackend(sim)
    assert len(backend.clients) == 1
    total = load_robot().total_mass
    for env in range(6):
        cid, body = client_and_body(backend, env)
        links = range(-1, backend.layout.num_links)
        mass = sum(p.getDynamicsInfo(body, link, physicsClientId=cid)[0] for link in links)
        assert mass == pytest.approx(backend.mass_scale[env] * total + backend.added_mass[env])
    backend.close()


# ---------------------------------------------------------------- terrains
@pytest.mark.parametrize("kind", ["stairs", "obstacles", "slope", "wave"])
def test_pybullet_ground_is_the_height_query(kind: str) -> None:
    """Rays that see the terrain alone (its collision group) hit it at ``ground_height``, robots present."""
    backend = PybulletBackend(SimSpec(num_envs=2, terrain={"type": kind, "rows": 2, "cols": 2, "difficulty": 0.9}))
    rng = np.random.default_rng(1)
    hx, hy = backend.terrain.half_extent
    x, y = rng.uniform(-hx - 1, hx + 1, 3000), rng.uniform(-hy - 1, hy + 1, 3000)
    x[:2], y[:2] = backend.state["base_pos"][:, 0].numpy(), backend.state["base_pos"][:, 1].numpy()  # under robots
    cid = backend.clients[0]
    hits = p.rayTestBatch(np.column_stack([x, y, np.full_like(x, 5.0)]).tolist(),
                          np.column_stack([x, y, np.full_like(x, -1.0)]).tolist(),
                          collisionFilterMask=TERRAIN_GROUP, physicsClientId=cid)
    z = np.array([h[3][2] for h in hits])
    expected = backend.ground_height(torch.from_numpy(x), torch.from_numpy(y)).numpy()
    assert np.abs(z - expected).max() < 1e-4  # exact up to ray precision and points on box edges
    assert np.ptp(expected) > 0.05  # the terrain is not flat
    backend.close()


@pytest.mark.parametrize("kind", ["stairs", "slope", "wave"])
def test_feet_stand_where_the_height_query_says_the_ground_is(kind: str) -> None:
    backend = PybulletBackend(SimSpec(num_envs=4, init=STILL_START, terrain={"type": kind, "difficulty": 0.5},
                                      termination={"base_contact": False}))
    # off the flat spawn platform, 1.6-2.2 m from the tile centres: on the treads / the slope
    rows = np.arange(4)
    xy = backend.terrain.origins[rows] + np.array([[1.6, 0.3], [-2.2, 0.0], [0.2, 1.9], [-0.4, -1.7]])
    z = backend.terrain.height(xy[:, 0], xy[:, 1]) + 0.42
    backend._place(rows, np.column_stack([xy, z]), np.tile([1.0, 0, 0, 0], (4, 1)),
                   np.tile(backend.default_joint_pos, (4, 1)), np.zeros((4, 3)), np.zeros((4, 3)))
    assert np.ptp(backend.terrain.height(xy[:, 0], xy[:, 1])) > 0.05 or kind == "wave"
    planted = []
    for _ in range(40):
        result = backend.step(torch.zeros(4, 12))
        assert not result.dones.any()
        down = backend.state["feet_contacts"] > 0
        planted.append(backend.state["feet_heights"][down])
    planted = torch.cat(planted[10:])
    assert len(planted) > 60
    # a foot in contact is on the ground the query reports (or against a riser, above the tread below it);
    # Bullet resolves a touch-down's penetration over a few steps, a few mm at most
    assert planted.min() > -0.005
    assert (planted.abs() < 0.003).float().mean() > 0.9
    backend.close()


def test_unsupported_configurations_are_spec_errors() -> None:
    sim = SimSpec(num_envs=1)
    with pytest.raises(SpecError, match="terrain 'mesh' is not supported on pybullet"):
        PybulletBackend(sim.model_copy(update={"terrain": sim.terrain.model_copy(update={"type": "mesh"})}))
    with pytest.raises(SpecError, match="not supported on pybullet") as info:
        PybulletBackend(sim.model_copy(update={"robot": "menagerie:unitree_go2"}))
    assert info.value.key == "sim.robot"
