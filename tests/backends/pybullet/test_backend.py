"""What is particular to the PyBullet backend: contact parameters, clients, every legged task stepping on it,
and parity with MuJoCo (the same robot, actions and seed give the same named state).  Standing, stepping,
resets, NaNs and the named state are tests/backends/test_base.py's."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
import torch
from lapp_backends.mujoco import MujocoBackend
from lapp_backends.pybullet import PybulletBackend
from lapp_backends.robots import ROBOTS_DIR, load_robot

from lapp_cli.env import TaskEnv
from lapp_cli.spec import SpecError
from lapp_cli.spec.models import SimSpec
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task
from tests.backends.conftest import trot_action
from tests.conftest import legged_task_files

torch.set_num_threads(1)

pytestmark = pytest.mark.integration


def client_and_body(backend: PybulletBackend, env: int) -> tuple[int, int]:
    return backend.clients[backend.client_of[env]], int(backend.bodies[env])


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


def test_unsupported_configurations_are_spec_errors() -> None:
    sim = SimSpec(num_envs=1)
    with pytest.raises(SpecError, match="terrain 'mesh' is not supported on pybullet"):
        PybulletBackend(sim.model_copy(update={"terrain": sim.terrain.model_copy(update={"type": "mesh"})}))
    with pytest.raises(SpecError, match="not supported on pybullet") as info:
        PybulletBackend(sim.model_copy(update={"robot": "menagerie:unitree_go2"}))
    assert info.value.key == "sim.robot"


GO2_STATE = schema_for("go2")  # the legged family's state schema, as the Go2 has it
STILL_START = {"joint_pos_scale": (1.0, 1.0), "base_vel": 0.0}


@pytest.fixture(scope="module")
def armature_free_robot(tmp_path_factory: pytest.TempPathFactory) -> str:
    text = (ROBOTS_DIR / "go2.toml").read_text(encoding="utf-8")
    text, count = re.subn(r"(?m)^armature = .*$", "armature = 0.0", text)
    assert count == 1
    path = tmp_path_factory.mktemp("robot") / "go2_no_armature.toml"
    path.write_text(text, encoding="utf-8")
    return str(path)


def _flying(robot: str) -> SimSpec:
    # randomised velocities, joints, pitch and commands, high enough to stay in the air for 0.2 s
    return SimSpec(num_envs=6, robot=robot, seed=5, commands={"lin_vel_x": (0.5, 1.5), "lin_vel_y": (-0.3, 0.3)},
                   randomization={"air_start_fraction": 1.0, "air_start_height": (2.0, 2.5),
                                  "air_start_pitch": (-0.5, 0.5), "mass_scale": (0.9, 1.1)})


def _differences(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> dict[str, float]:
    return {name: float((a[name] - b[name]).abs().max()) for name in GO2_STATE}


def test_every_entry_has_the_same_shape_and_unit_on_both_backends(armature_free_robot: str) -> None:
    mj, pb = MujocoBackend(_flying(armature_free_robot)), PybulletBackend(_flying(armature_free_robot))
    for name in GO2_STATE:
        assert mj.state[name].shape == pb.state[name].shape == (6, *GO2_STATE[name].shape), name
        assert mj.state[name].dtype == pb.state[name].dtype == torch.float32, name
    at_reset = _differences(mj.state, pb.state)
    assert max(at_reset.values()) < 1e-5, {k: v for k, v in at_reset.items() if v >= 1e-5}
    gen = torch.Generator().manual_seed(0)
    for _ in range(10):
        actions = torch.randn(6, 12, generator=gen)
        rm, rp = mj.step(actions), pb.step(actions)
        assert not rm.dones.any() and not rp.dones.any()
    in_flight = _differences(mj.state, pb.state)
    assert max(in_flight.values()) < 2e-3, {k: v for k, v in in_flight.items() if v >= 2e-3}
    assert pb.state["base_lin_vel"].abs().max() > 0.3 and pb.state["torques"].abs().max() > 5  # nothing trivial
    pb.close()


def _trot(backend: MujocoBackend | PybulletBackend, seconds: float) -> dict[str, np.ndarray]:
    out: dict[str, list[np.ndarray]] = {"height": [], "pitch": [], "contacts": [], "x": []}
    for k in range(round(seconds / backend.dt)):
        result = backend.step(trot_action(k, backend.dt))
        assert not result.dones.any()
        s = backend.state
        out["height"].append(s["base_height"][0, 0].numpy().copy())
        out["pitch"].append(s["base_rpy"][0, 1].numpy().copy())
        out["contacts"].append(s["feet_contacts"][0].numpy().copy())
        out["x"].append(s["base_pos"][0, 0].numpy().copy())
    return {k: np.array(v) for k, v in out.items()}


def test_the_same_joint_targets_give_the_same_gait_on_both_backends() -> None:
    sim = SimSpec(num_envs=1, init=STILL_START, commands={"lin_vel_x": (0.0, 0.0)})  # the defaults otherwise
    mj, pb = _trot(MujocoBackend(sim), 4.0), _trot(PybulletBackend(sim), 4.0)
    dh = np.abs(mj["height"] - pb["height"])
    dpitch = np.abs(mj["pitch"] - pb["pitch"])
    # measured: height 5 mm mean / 33 mm max, pitch 0.04 rad mean / 0.12 max, contacts agree 83-90 % per foot
    assert dh.mean() < 0.015 and dh.max() < 0.06
    assert dpitch.mean() < 0.08 and dpitch.max() < 0.25
    agree = (mj["contacts"] == pb["contacts"]).mean(axis=0)
    assert (agree > 0.75).all(), agree
    # the same stepping rhythm: each foot is down in its stance half-cycle and up in its swing (calf folded)
    k = np.arange(len(mj["contacts"]))[50:]
    for leg, phase in enumerate((0.0, math.pi, math.pi, 0.0)):  # FL FR RL RR
        fold = -np.cos(2 * math.pi * 1.5 * k * sim.policy_dt + phase)  # the calf fold of trot_action
        swing, stance = fold > 0.5, fold < -0.5
        (mj_stance, mj_swing), (pb_stance, pb_swing) = [
            (run["contacts"][50:, leg][stance].mean(), run["contacts"][50:, leg][swing].mean()) for run in (mj, pb)]
        assert min(mj_stance, pb_stance) > 0.9
        # measured swing shares: front 0.08-0.24, rear 0.32-0.41 on MuJoCo and 0.60-0.69 on PyBullet, whose
        # rigid contact registers the rear feet's scuffing more often (not the armature: MuJoCo without it
        # gives 0.45 and 0.28)
        assert max(mj_swing, pb_swing) < (0.35 if leg < 2 else 0.8)
        assert abs(mj_swing - pb_swing) < 0.35
    # and both walk forward (how far depends most on the contact model: 0.46 m and 0.27 m measured)
    assert mj["x"][-1] - mj["x"][0] > 0.1 and pb["x"][-1] - pb["x"][0] > 0.1


def test_reset_draws_are_shared_with_mujoco() -> None:
    """Same seed, same spawn poses, commands and randomised masses: the backends are interchangeable."""
    sim = SimSpec(num_envs=8, seed=11, terrain={"type": "slope"}, randomization={"mass_scale": (0.8, 1.2)})
    mj, pb = MujocoBackend(sim), PybulletBackend(sim)
    for name in ("base_pos", "base_rpy", "joint_pos", "command", "base_lin_vel", "base_ang_vel", "ground_height"):
        assert torch.allclose(mj.state[name], pb.state[name], atol=1e-5), name
    masses = mj.batch.expand("body_mass").sum(axis=1)
    assert np.allclose(masses, pb.mass_scale * mj.robot.total_mass)
    ids = torch.tensor([2, 5])
    mj.reset(ids)
    pb.reset(ids)
    assert torch.allclose(mj.state["base_pos"], pb.state["base_pos"], atol=1e-5)
    pb.close()


TASK_FILES = legged_task_files()


@pytest.mark.parametrize("path", TASK_FILES, ids=[p.stem for p in TASK_FILES])
def test_task_runs_fifty_steps_through_the_task_env(path: Path) -> None:
    spec = load_task(path, ["sim.backend=pybullet", "sim.num_envs=4"])
    env = TaskEnv(spec)
    assert isinstance(env.backend, PybulletBackend)
    gen = torch.Generator().manual_seed(0)
    rewards = []
    for _ in range(50):
        out = env.step(torch.randn(4, env.num_actions, generator=gen))
        assert env.nan_resets == 0
        assert torch.isfinite(out.obs).all() and torch.isfinite(out.reward).all()
        rewards.append(out.reward)
    for name, tensor in env.state.items():
        assert torch.isfinite(tensor).all(), name
    assert torch.stack(rewards).std() > 0  # the reward terms see a moving robot
    env.close()
