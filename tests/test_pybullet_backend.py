"""The PyBullet backend on real PyBullet: the generated URDF, standing, stepping, contact, resets, NaNs, terrain."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pybullet as p
import pytest
import torch
from lapp_backends.base import Backend
from lapp_backends.pybullet import PybulletBackend
from lapp_backends.pybullet.terrain import TERRAIN_GROUP
from lapp_backends.pybullet.urdf import build_urdf, quat_to_rpy
from lapp_backends.robots import load_robot

from lapp_cli.spec import SpecError
from lapp_cli.spec.models import SimSpec
from lapp_cli.state import STATE_VARIABLES

torch.set_num_threads(1)
STILL_START = {"joint_pos_scale": (1.0, 1.0), "base_vel": 0.0}  # exactly the default pose, at rest


def trot_action(k: int, dt: float) -> torch.Tensor:
    """The open-loop trot of tests/test_mujoco_backend.py: diagonal pairs half a cycle apart."""
    action = np.zeros(12)
    freq, thigh, calf = 1.5, 0.4, 1.0  # Hz, rad, rad
    for leg, phase in ((0, 0.0), (3, 0.0), (1, math.pi), (2, math.pi)):  # FL+RR, then FR+RL
        phi = 2 * math.pi * freq * k * dt + phase
        action[3 * leg + 1] = thigh * math.sin(phi)
        action[3 * leg + 2] = -calf * max(0.0, -math.cos(phi))
    return torch.tensor(action / 0.25, dtype=torch.float32)[None]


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


# ---------------------------------------------------------------- standing and walking
def test_backend_follows_the_protocol() -> None:
    backend = PybulletBackend(SimSpec(num_envs=2))
    assert isinstance(backend, Backend)
    assert backend.dt == pytest.approx(0.02)
    assert backend.num_actions == 12
    backend.close()


def test_stands_three_seconds_at_the_default_pose() -> None:
    backend = PybulletBackend(SimSpec(num_envs=3, init=STILL_START))
    zeros, heights = torch.zeros(3, 12), []
    for _ in range(round(3.0 / backend.dt)):
        result = backend.step(zeros)
        assert not result.dones.any(), "a still robot must neither fall nor time out"
        heights.append(backend.state["base_height"][:, 0].numpy().copy())
    last = np.array(heights[-50:])  # the last second
    assert last.min() > 0.22 and last.max() < 0.36
    # settled, not bouncing: what is left is a slow (~0.5 Hz) pitch rocking of +-7 mm on the kp 20 legs, which
    # Bullet's rigid contacts do not damp as MuJoCo's soft ones do (MuJoCo's test: < 0.01)
    assert np.ptp(last, axis=0).max() < 0.02
    s = backend.state
    assert (s["feet_contacts"] == 1).all()
    assert s["time"][0, 0] == pytest.approx(3.0)
    assert -s["feet_heights"].min() < 0.002  # rigid contact: the feet do not sink
    weight = load_robot().total_mass * 9.81
    assert s["feet_contact_forces"][0, :, 2].sum() == pytest.approx(weight, rel=0.03)
    backend.close()


def test_open_loop_trot_walks_forward_on_alternating_diagonals() -> None:
    backend = PybulletBackend(SimSpec(num_envs=1, init=STILL_START, commands={"lin_vel_x": (0.0, 0.0)}))
    start = backend.state["base_pos"][0].clone()
    contacts = []
    # 6 s rather than MuJoCo's 4: PyBullet keeps both pairs down a little longer at each touch-down, so the
    # FL+RR-only share is 0.100 at 4 s (0.116 at 6 s), right on the bound; the gait itself is the same
    for k in range(round(6.0 / backend.dt)):
        result = backend.step(trot_action(k, backend.dt))
        assert not result.dones.any()
        contacts.append(backend.state["feet_contacts"][0].numpy().copy())
    moved = backend.state["base_pos"][0] - start
    assert moved[0] > 0.2
    c = np.array(contacts[round(1.0 / backend.dt):]) > 0  # after the first second
    fl, fr, rl, rr = c.T
    assert np.corrcoef(fl, rr)[0, 1] > 0.3 and np.corrcoef(fr, rl)[0, 1] > 0.3
    assert np.corrcoef(fl, fr)[0, 1] < -0.3
    assert (fl & rr & ~fr & ~rl).mean() > 0.1 and (fr & rl & ~fl & ~rr).mean() > 0.1
    backend.close()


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


# ---------------------------------------------------------------- the named state
def test_every_named_state_entry_has_its_documented_shape() -> None:
    backend = PybulletBackend(SimSpec(num_envs=5))
    for _ in range(3):
        backend.step(torch.randn(5, 12) * 0.3)
    assert set(backend.state) == set(STATE_VARIABLES)
    for name, var in STATE_VARIABLES.items():
        tensor = backend.state[name]
        assert tensor.shape == (5, *var.shape), name
        assert tensor.dtype == torch.float32 and tensor.device.type == "cpu", name
        assert torch.isfinite(tensor).all(), name
    s = backend.state
    cid, body = client_and_body(backend, 2)
    joints = [js[0] for js in p.getJointStates(body, backend.layout.joints, physicsClientId=cid)]
    assert torch.allclose(s["joint_pos"][2], torch.tensor(joints, dtype=torch.float32))
    assert torch.allclose(s["base_height"][:, 0] + s["ground_height"][:, 0], s["base_pos"][:, 2])
    assert torch.allclose(s["projected_gravity"].norm(dim=1), torch.ones(5))
    assert torch.allclose(s["time"][:, 0], torch.full((5,), 0.06))
    assert torch.equal(s["actions"] != 0, torch.ones(5, 12, dtype=torch.bool))
    assert (s["torques"].abs() <= torch.tensor([23.7, 23.7, 45.43] * 4) + 1e-4).all()
    backend.close()


def test_state_is_updated_in_place() -> None:
    backend = PybulletBackend(SimSpec(num_envs=2))
    views = dict(backend.state)
    before = views["base_pos"].clone()
    backend.step(torch.zeros(2, 12))
    assert all(backend.state[k] is v for k, v in views.items())
    assert not torch.equal(views["base_pos"], before)
    backend.close()


def _random_spec(num_envs: int) -> SimSpec:
    return SimSpec(num_envs=num_envs, seed=3,
                   randomization={"friction": (0.5, 1.25), "added_mass": (-0.5, 1.0), "mass_scale": (0.9, 1.1),
                                  "push_interval_s": 0.1, "push_vel": 0.3},
                   commands={"resample_s": 0.2})


def test_resetting_some_envs_leaves_the_others_bit_identical() -> None:
    a, b = PybulletBackend(_random_spec(6)), PybulletBackend(_random_spec(6))
    assert len(a.clients) == 1  # six robots share one client: the independence is not from separate worlds
    gen = torch.Generator().manual_seed(0)
    for k in range(30):
        actions = torch.randn(6, 12, generator=gen) * 0.3
        ra, rb = a.step(actions), b.step(actions)
        if k == 10:
            a.reset(torch.tensor([1, 4]))
        a.reset(ra.dones)
        b.reset(rb.dones)
    others = [0, 2, 3, 5]
    for name in STATE_VARIABLES:
        assert torch.equal(a.state[name][others], b.state[name][others]), name
    assert not torch.equal(a.state["base_pos"][[1, 4]], b.state["base_pos"][[1, 4]])
    a.close()
    b.close()


def test_an_injected_nan_resets_exactly_that_env_and_spares_its_client() -> None:
    backend = PybulletBackend(SimSpec(num_envs=4))
    assert len(backend.clients) == 1
    backend.step(torch.zeros(4, 12))
    cid, body = client_and_body(backend, 2)
    p.resetJointState(body, backend.layout.joints[2], -1.5, float("nan"), physicsClientId=cid)
    cid, body = client_and_body(backend, 3)
    p.resetBaseVelocity(body, [1e4, 0, 0], [0, 0, 0], physicsClientId=cid)  # an exploding one too
    result = backend.step(torch.zeros(4, 12))
    assert result.terminated.tolist() == [False, False, True, True]
    assert result.info["nan_resets"] == 2
    assert all(torch.isfinite(v).all() for v in backend.state.values())
    backend.reset(result.dones)
    for _ in range(40):
        result = backend.step(torch.zeros(4, 12))
        assert result.info["nan_resets"] == 0 and not result.dones.any()
    # every robot, the NaN one included, still stands on the ground: collision detection survived
    assert (backend.state["base_height"][:, 0] > 0.2).all()
    assert (backend.state["feet_contacts"] == 1).all()
    backend.close()


def test_time_out_is_reported_apart_from_termination() -> None:
    backend = PybulletBackend(SimSpec(num_envs=2, episode_length_s=0.1, init=STILL_START))
    flags = [backend.step(torch.zeros(2, 12)) for _ in range(5)]
    assert [bool(r.time_outs.all()) for r in flags] == [False] * 4 + [True]
    assert not any(r.terminated.any() for r in flags)
    backend.close()


def test_commands_are_sampled_from_the_ranges_and_resampled() -> None:
    sim = SimSpec(num_envs=16, commands={"lin_vel_x": (0.5, 1.5), "lin_vel_y": (-0.3, 0.3),
                                         "ang_vel_yaw": (-1.0, 0.0), "resample_s": 0.1})
    backend = PybulletBackend(sim)
    first = backend.state["command"].clone()
    lo, hi = torch.tensor([0.5, -0.3, -1.0]), torch.tensor([1.5, 0.3, 0.0])
    assert ((first >= lo) & (first <= hi)).all()
    for _ in range(4):
        backend.step(torch.zeros(16, 12))
    assert torch.equal(backend.state["command"], first)
    backend.step(torch.zeros(16, 12))  # 5 policy steps = 0.1 s
    assert not torch.equal(backend.state["command"], first)
    assert ((backend.state["command"] >= lo) & (backend.state["command"] <= hi)).all()
    backend.close()


def test_air_starts_and_randomised_mass() -> None:
    sim = SimSpec(num_envs=32, randomization={"air_start_fraction": 0.5, "air_start_height": (0.8, 1.0),
                                              "air_start_pitch": (0.3, 0.5), "mass_scale": (0.8, 0.9),
                                              "added_mass": (1.0, 2.0)})
    backend = PybulletBackend(sim)
    height = backend.state["base_height"][:, 0]
    air = height > 0.7
    assert 4 <= int(air.sum()) <= 28
    assert ((height[air] >= 0.8) & (height[air] <= 1.0)).all()
    pitch = backend.state["base_rpy"][air, 1]
    assert ((pitch >= 0.3 - 1e-6) & (pitch <= 0.5 + 1e-6)).all()
    total = load_robot().total_mass
    masses = []
    for env in range(32):
        cid, body = client_and_body(backend, env)
        masses.append(sum(p.getDynamicsInfo(body, link, physicsClientId=cid)[0]
                          for link in range(-1, backend.layout.num_links)))
        assert masses[-1] == pytest.approx(backend.mass_scale[env] * total + backend.added_mass[env])
    masses = np.array(masses)
    assert (masses >= 0.8 * total + 1.0 - 1e-9).all() and (masses <= 0.9 * total + 2.0 + 1e-9).all()
    assert np.unique(masses).size == 32
    backend.close()


def test_base_contact_terminates_and_thigh_contact_counts() -> None:
    backend = PybulletBackend(SimSpec(num_envs=2, init=STILL_START))
    # lay robot 0 on its back: base on the ground -> terminated on the next step
    x, y = backend.state["base_pos"][0, :2].tolist()
    backend._place(np.array([0]), np.array([[x, y, 0.05]]), np.array([[0.0, 1.0, 0.0, 0.0]]),
                   backend.default_joint_pos[None], np.zeros((1, 3)), np.zeros((1, 3)))
    result = backend.step(torch.zeros(2, 12))
    assert result.terminated.tolist() == [True, False]
    assert backend.state["base_contact"][0, 0] == 1 and backend.state["base_contact"][1, 0] == 0
    backend.close()
    # crouch fully (base contact not terminal here): the thighs and calves come down on the ground
    backend = PybulletBackend(SimSpec(num_envs=1, init=STILL_START, termination={"base_contact": False}))
    crouch = (np.tile([0.0, 1.2, -2.7], 4) - backend.default_joint_pos) / 0.25
    seen = []
    for _ in range(60):
        result = backend.step(torch.tensor(crouch, dtype=torch.float32)[None])
        assert not result.terminated.any()
        seen.append((backend.state["collisions"][0, 0].item(), backend.state["base_contact"][0, 0].item()))
    assert seen[0] == (0.0, 0.0)
    assert max(c for c, _ in seen) >= 2 and max(b for _, b in seen) == 1.0
    backend.close()


def test_flight_bookkeeping() -> None:
    sim = SimSpec(num_envs=3, init={"joint_pos_scale": (1.0, 1.0)},
                  randomization={"air_start_fraction": 1.0, "air_start_height": (0.7, 0.7),
                                 "air_start_pitch": (-0.4, 0.4)})
    backend = PybulletBackend(sim)
    s, dt = backend.state, backend.dt
    backend.step(torch.zeros(3, 12))
    assert (s["feet_contacts"] == 0).all() and (s["feet_slip_speed"] == 0).all()
    assert torch.allclose(s["feet_air_time"], torch.full((3, 4), dt))
    first = torch.full((3, 4), -1)
    for k in range(2, 40):
        backend.step(torch.zeros(3, 12))
        new = (s["feet_touchdown"] > 0) & (first < 0)
        first[new] = k
        for env, foot in new.nonzero().tolist():
            assert s["feet_last_air_time"][env, foot] == pytest.approx(k * dt, abs=1e-5)
            assert s["feet_air_time"][env, foot] == 0
    assert (first > 0).all()  # every foot landed
    assert (first * dt > math.sqrt(2 * 0.25 / 9.81)).all()  # at least the time to fall the last ~0.25 m
    assert (s["base_height_max"][:, 0] >= 0.7 - 1e-5).all()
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
