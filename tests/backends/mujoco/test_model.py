"""The generated MJCF: it compiles with the description's numbers, and the foot contact it sets (friction,
restitution) holds on a one-foot rig in plain MuJoCo."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest
import torch
from lapp_backends.mujoco.model import build_mjcf, geom_xml, option_xml, restitution_solref
from lapp_backends.robots import load_robot
from lapp_backends.terrain import build_terrain

from lapp_cli.spec.models import SimSpec

torch.set_num_threads(1)


@pytest.mark.unit
def test_mjcf_compiles_with_the_description() -> None:
    robot, sim = load_robot(), SimSpec(control={"kp": 25.0, "kd": 0.7})
    model = mujoco.MjModel.from_xml_string(build_mjcf(robot, sim, build_terrain(sim.terrain)))
    assert model.nu == 12 and model.nq == 19 and model.opt.timestep == sim.dt
    assert model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL and model.opt.impratio == sim.solver.impratio
    assert np.allclose(model.actuator_gainprm[:, 0], 25.0) and np.allclose(model.actuator_biasprm[:, 2], -0.7)
    assert np.allclose(np.abs(model.actuator_forcerange[:, 1]), [23.7, 23.7, 45.43] * 4)
    assert model.body_mass.sum() == pytest.approx(robot.total_mass)


@pytest.mark.unit
def test_restitution_zero_keeps_the_robot_contact() -> None:
    robot = load_robot()
    foot = robot.foot_contact
    assert np.array_equal(restitution_solref(0.0, foot.solref, foot.solimp), foot.solref)
    direct = restitution_solref(np.array([[0.5], [0.9]]), foot.solref, foot.solimp)
    assert direct.shape == (2, 1, 2) and (direct < 0).all()  # MuJoCo's (-stiffness, -damping) form
    assert direct[0, 0, 0] == direct[1, 0, 0] and direct[1, 0, 1] > direct[0, 0, 1]  # less damping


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


@pytest.mark.integration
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


@pytest.mark.integration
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
