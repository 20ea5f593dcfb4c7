"""What is particular to the MuJoCo backend: its fast solver against a resolved one, its foot contact,
its frames against MuJoCo's own integration.  The rest is tests/test_backend_conformance.py."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest
import torch
from lapp_backends.mujoco import MujocoBackend
from lapp_backends.mujoco.model import geom_xml, option_xml, restitution_solref
from lapp_backends.robots import load_robot

from lapp_cli.spec.models import SimSpec

torch.set_num_threads(1)
STILL_START = {"joint_pos_scale": (1.0, 1.0), "base_vel": 0.0}  # exactly the default pose, at rest
# a well-resolved contact (no creep, stiff friction): the reference the fast defaults are measured against
RESOLVED = {"cone": "elliptic", "impratio": 100.0, "iterations": 100, "ls_iterations": 50}


def run_zero_action(sim: SimSpec, seconds: float) -> tuple[MujocoBackend, list[dict[str, np.ndarray]]]:
    backend = MujocoBackend(sim)
    zeros = torch.zeros(backend.num_envs, backend.num_actions)
    history = []
    for _ in range(round(seconds / backend.dt)):
        result = backend.step(zeros)
        assert not result.dones.any(), "a still robot must neither fall nor time out"
        history.append({k: v.numpy().copy() for k, v in backend.state.items()})
    return backend, history


def test_zero_action_holds_the_base_and_feet_barely_sink() -> None:
    _, fast = run_zero_action(SimSpec(num_envs=1, init=STILL_START), 3.0)
    _, ref = run_zero_action(SimSpec(num_envs=1, init=STILL_START, solver=RESOLVED), 3.0)
    nominal = ref[-1]["base_height"][0, 0]
    assert 0.24 < nominal < 0.32  # kp 20 against the robot's weight, feet that do not creep
    assert abs(fast[-1]["base_height"][0, 0] - nominal) < 0.03
    sink = -min(h["feet_heights"].min() for h in fast[-50:])  # lowest foot point below the ground
    assert sink < 0.002
    weight = load_robot().total_mass * 9.81
    assert fast[-1]["feet_contact_forces"][0, :, 2].sum() == pytest.approx(weight, rel=0.03)


def _foot_rig(sim: SimSpec, mass: float, drop: float = 0.002) -> mujoco.MjModel:
    """One Go2 foot (its real geom and contact settings) under a translating block of ``mass`` kg."""
    robot = load_robot()
    foot = robot.geom(robot.feet[0])
    solref = restitution_solref(sim.terrain.restitution, foot.contact.solref, foot.contact.solimp)
    xml = f"""<mujoco>{option_xml(sim)}
      <worldbody>
        <geom type="plane" size="0 0 1" contype="0" conaffinity="1" condim="3" friction="1 0.005 0.0001"/>
        <body name="load" pos="0 0 {foot.size[0] + drop}">
          <joint type="slide" axis="1 0 0"/><joint type="slide" axis="0 1 0"/><joint type="slide" axis="0 0 1"/>
          <inertial pos="0 0 0" mass="{mass}" diaginertia="0.01 0.01 0.01"/>
          {geom_xml(dataclasses.replace(foot, pos=(0.0, 0.0, 0.0)), sim.terrain.friction, solref)}
        </body>
      </worldbody></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


@pytest.mark.parametrize("share", [0.25, 1.0])  # one foot's share of the weight, and all of it
def test_loaded_foot_does_not_slide_below_the_friction_limit(share: float) -> None:
    sim = SimSpec()
    robot = load_robot()
    mass = share * robot.total_mass
    model = _foot_rig(sim, mass)
    mu = robot.geom(robot.feet[0]).contact.friction[0] * sim.terrain.friction
    normal = mass * 9.81
    for fraction in (0.3, 0.6, 0.9):
        data = mujoco.MjData(model)
        for _ in range(round(0.5 / sim.dt)):  # settle onto the ground
            mujoco.mj_step(model, data)
        data.xfrc_applied[1, 0] = fraction * mu * normal
        x0 = data.qpos[0]
        for _ in range(round(1.0 / sim.dt)):
            mujoco.mj_step(model, data)
        speed = (data.qpos[0] - x0) / 1.0
        assert abs(speed) < 0.01, f"slid {speed:.4f} m/s at {fraction} of mu N"
    # and above the limit it does slide: the test can tell the difference
    data = mujoco.MjData(model)
    data.xfrc_applied[1, 0] = 1.3 * mu * normal
    for _ in range(round(1.0 / sim.dt)):
        mujoco.mj_step(model, data)
    assert data.qvel[0] > 0.5


@pytest.mark.parametrize("restitution", [0.0, 0.5, 0.8])
def test_ground_restitution_sets_the_bounce(restitution: float) -> None:
    sim = SimSpec(terrain={"restitution": restitution})
    drop = 0.1
    model = _foot_rig(sim, load_robot().total_mass / 4, drop=drop)
    data = mujoco.MjData(model)
    rebound, touched = 0.0, False
    for _ in range(round(0.6 / sim.dt)):  # one bounce
        mujoco.mj_step(model, data)
        touched |= data.ncon > 0 and data.contact[0].dist < 0
        if touched:
            rebound = max(rebound, data.qpos[2] + drop)
    measured = math.sqrt(rebound / drop)  # e = sqrt(rebound height / drop height)
    assert measured == pytest.approx(restitution, abs=0.1)


def test_base_velocities_are_in_their_documented_frames() -> None:
    """World linear and body angular velocity, checked against MuJoCo's own integration in flight (the
    frame-free checks and the flight bookkeeping are in tests/test_backend_conformance.py)."""
    sim = SimSpec(num_envs=3, init={"joint_pos_scale": (1.0, 1.0)},
                  randomization={"air_start_fraction": 1.0, "air_start_height": (0.7, 0.7),
                                 "air_start_pitch": (-0.4, 0.4)})
    backend = MujocoBackend(sim)
    s, qpos, dt = backend.state, backend.batch.bind("qpos"), backend.dt
    pos0, vel0 = s["base_pos"].double().clone(), s["base_lin_vel_world"].double().clone()
    quat0, ang0 = qpos[:, 3:7].copy(), s["base_ang_vel"].double().clone()
    backend.step(torch.zeros(3, 12))
    # world-frame linear velocity: the base moves horizontally by its mean velocity (in flight)
    mean_vel = 0.5 * (vel0 + s["base_lin_vel_world"].double())
    assert torch.allclose((s["base_pos"].double() - pos0)[:, :2] / dt, mean_vel[:, :2], atol=3e-3)
    # body-frame angular velocity: integrating it turns the base as the simulator did
    mean_ang = (0.5 * (ang0 + s["base_ang_vel"].double())).numpy()
    for i in range(3):
        q = quat0[i].copy()
        mujoco.mju_quatIntegrate(q, mean_ang[i], dt)
        assert np.abs(np.abs(np.dot(q, qpos[i, 3:7])) - 1.0) < 1e-5
