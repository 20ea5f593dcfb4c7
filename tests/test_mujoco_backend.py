"""The MuJoCo backend on real MuJoCo: standing, stepping, honest contact, resets, NaNs, named state."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest
import torch
from lapp_backends.base import Backend
from lapp_backends.mujoco import MujocoBackend
from lapp_backends.mujoco.model import geom_xml, option_xml, restitution_solref
from lapp_backends.robots import load_robot

from lapp_cli.spec.models import SimSpec
from lapp_cli.state import STATE_VARIABLES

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


def test_backend_follows_the_protocol() -> None:
    backend = MujocoBackend(SimSpec(num_envs=2))
    assert isinstance(backend, Backend)
    assert backend.dt == pytest.approx(0.02)
    assert backend.num_actions == 12


def test_stands_three_seconds_at_the_default_pose() -> None:
    _, history = run_zero_action(SimSpec(num_envs=3, init=STILL_START), 3.0)
    heights = np.array([h["base_height"][:, 0] for h in history[-50:]])  # the last second
    assert heights.min() > 0.22 and heights.max() < 0.36
    assert np.ptp(heights, axis=0).max() < 0.01  # settled, not bouncing
    assert (history[-1]["feet_contacts"] == 1).all()
    assert history[-1]["time"][0, 0] == pytest.approx(3.0)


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


def test_open_loop_trot_walks_forward_on_alternating_diagonals() -> None:
    backend = MujocoBackend(SimSpec(num_envs=1, init=STILL_START, commands={"lin_vel_x": (0.0, 0.0)}))
    start = backend.state["base_pos"][0].clone()
    contacts = []
    freq, thigh, calf = 1.5, 0.4, 1.0  # Hz, rad, rad
    for k in range(round(4.0 / backend.dt)):
        action = np.zeros(12)
        for leg, phase in ((0, 0.0), (3, 0.0), (1, math.pi), (2, math.pi)):  # FL+RR, then FR+RL
            phi = 2 * math.pi * freq * k * backend.dt + phase
            action[3 * leg + 1] = thigh * math.sin(phi)  # the thigh angle grows in stance: foot sweeps back
            action[3 * leg + 2] = -calf * max(0.0, -math.cos(phi))  # fold the calf to lift the swing foot
        result = backend.step(torch.tensor(action / 0.25, dtype=torch.float32)[None])
        assert not result.dones.any()
        contacts.append(backend.state["feet_contacts"][0].numpy().copy())
    moved = backend.state["base_pos"][0] - start
    assert moved[0] > 0.2
    c = np.array(contacts[round(1.0 / backend.dt):]) > 0  # after the first second
    fl, fr, rl, rr = c.T
    assert np.corrcoef(fl, rr)[0, 1] > 0.3 and np.corrcoef(fr, rl)[0, 1] > 0.3
    assert np.corrcoef(fl, fr)[0, 1] < -0.3
    assert (fl & rr & ~fr & ~rl).mean() > 0.1 and (fr & rl & ~fl & ~rr).mean() > 0.1


def test_every_named_state_entry_has_its_documented_shape() -> None:
    backend = MujocoBackend(SimSpec(num_envs=5))
    for _ in range(3):
        backend.step(torch.randn(5, 12) * 0.3)
    assert set(backend.state) == set(STATE_VARIABLES)
    for name, var in STATE_VARIABLES.items():
        tensor = backend.state[name]
        assert tensor.shape == (5, *var.shape), name
        assert tensor.dtype == torch.float32 and tensor.device.type == "cpu", name
        assert torch.isfinite(tensor).all(), name
    s = backend.state
    # spot checks of units and frames against the raw simulator state
    qpos = torch.from_numpy(backend.batch.bind("qpos")).float()
    assert torch.allclose(s["joint_pos"], qpos[:, 7:])
    assert torch.allclose(s["base_height"][:, 0] + s["ground_height"][:, 0], qpos[:, 2])
    assert torch.allclose(s["projected_gravity"].norm(dim=1), torch.ones(5))
    assert torch.allclose(s["time"][:, 0], torch.full((5,), 0.06))
    assert torch.equal(s["actions"] != 0, torch.ones(5, 12, dtype=torch.bool))


def test_state_is_updated_in_place() -> None:
    backend = MujocoBackend(SimSpec(num_envs=2))
    views = dict(backend.state)
    before = views["base_pos"].clone()
    backend.step(torch.zeros(2, 12))
    assert all(backend.state[k] is v for k, v in views.items())
    assert not torch.equal(views["base_pos"], before)


def _random_spec(num_envs: int) -> SimSpec:
    return SimSpec(num_envs=num_envs, seed=3,
                   randomization={"friction": (0.5, 1.25), "added_mass": (-0.5, 1.0), "mass_scale": (0.9, 1.1),
                                  "push_interval_s": 0.1, "push_vel": 0.3},
                   commands={"resample_s": 0.2})


def test_resetting_some_envs_leaves_the_others_bit_identical() -> None:
    a, b = MujocoBackend(_random_spec(6)), MujocoBackend(_random_spec(6))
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
    assert np.array_equal(a.batch.bind("qpos")[others], b.batch.bind("qpos")[others])
    assert not torch.equal(a.state["base_pos"][[1, 4]], b.state["base_pos"][[1, 4]])


def test_an_injected_nan_resets_exactly_that_env() -> None:
    backend = MujocoBackend(SimSpec(num_envs=4))
    backend.step(torch.zeros(4, 12))
    backend.batch.bind("qvel")[2, 8] = np.nan
    backend.batch.bind("qvel")[3, 0] = 1e6  # an exploding one too
    result = backend.step(torch.zeros(4, 12))
    assert result.terminated.tolist() == [False, False, True, True]
    assert result.info["nan_resets"] == 2
    assert all(torch.isfinite(v).all() for v in backend.state.values())
    backend.reset(result.dones)
    for _ in range(5):
        result = backend.step(torch.zeros(4, 12))
        assert result.info["nan_resets"] == 0 and not result.dones.any()
    assert (backend.state["base_height"][:, 0] > 0.2).all()


def test_time_out_is_reported_apart_from_termination() -> None:
    backend = MujocoBackend(SimSpec(num_envs=2, episode_length_s=0.1, init=STILL_START))
    flags = [backend.step(torch.zeros(2, 12)) for _ in range(5)]
    assert [bool(r.time_outs.all()) for r in flags] == [False] * 4 + [True]
    assert not any(r.terminated.any() for r in flags)


def test_commands_are_sampled_from_the_ranges_and_resampled() -> None:
    sim = SimSpec(num_envs=64, commands={"lin_vel_x": (0.5, 1.5), "lin_vel_y": (-0.3, 0.3),
                                         "ang_vel_yaw": (-1.0, 0.0), "resample_s": 0.1})
    backend = MujocoBackend(sim)
    first = backend.state["command"].clone()
    lo, hi = torch.tensor([0.5, -0.3, -1.0]), torch.tensor([1.5, 0.3, 0.0])
    assert ((first >= lo) & (first <= hi)).all()
    for _ in range(4):
        backend.step(torch.zeros(64, 12))
    assert torch.equal(backend.state["command"], first)
    backend.step(torch.zeros(64, 12))  # 5 policy steps = 0.1 s
    assert not torch.equal(backend.state["command"], first)
    assert ((backend.state["command"] >= lo) & (backend.state["command"] <= hi)).all()


def test_air_starts_and_randomised_mass() -> None:
    sim = SimSpec(num_envs=32, randomization={"air_start_fraction": 0.5, "air_start_height": (0.8, 1.0),
                                              "air_start_pitch": (0.3, 0.5), "mass_scale": (0.8, 0.9)})
    backend = MujocoBackend(sim)
    height = backend.state["base_height"][:, 0]
    air = height > 0.7
    assert 4 <= int(air.sum()) <= 28
    assert ((height[air] >= 0.8) & (height[air] <= 1.0)).all()
    pitch = backend.state["base_rpy"][air, 1]
    assert ((pitch >= 0.3 - 1e-6) & (pitch <= 0.5 + 1e-6)).all()
    masses = backend.batch.expand("body_mass").sum(axis=1)
    total = load_robot().total_mass
    assert (masses >= 0.8 * total - 1e-9).all() and (masses <= 0.9 * total + 1e-9).all()
    assert np.unique(masses).size == 32


def test_base_contact_terminates_and_thigh_contact_counts() -> None:
    backend = MujocoBackend(SimSpec(num_envs=2, init=STILL_START))
    qpos = backend.batch.bind("qpos")
    # lay the robot on its back: base on the ground -> terminated on the next step
    backend.batch.reset([0], stage=0)
    qpos[0, 2], qpos[0, 3:7] = 0.05, (0.0, 1.0, 0.0, 0.0)
    qpos[0, 7:] = backend.default_joint_pos
    backend.batch.forward([0])
    result = backend.step(torch.zeros(2, 12))
    assert result.terminated.tolist() == [True, False]
    assert backend.state["base_contact"][0, 0] == 1 and backend.state["base_contact"][1, 0] == 0
    # crouch fully (base contact not terminal here): the rear thighs come down on the ground
    backend = MujocoBackend(SimSpec(num_envs=1, init=STILL_START, termination={"base_contact": False}))
    crouch = (np.tile([0.0, 1.2, -2.7], 4) - backend.default_joint_pos) / 0.25
    seen = []
    for _ in range(60):
        result = backend.step(torch.tensor(crouch, dtype=torch.float32)[None])
        assert not result.terminated.any()
        seen.append((backend.state["collisions"][0, 0].item(), backend.state["base_contact"][0, 0].item()))
    assert seen[0] == (0.0, 0.0)
    assert max(c for c, _ in seen) >= 2 and max(b for _, b in seen) == 1.0


def test_frames_and_flight_bookkeeping() -> None:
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
    # the same vectors agree across frames (dot products with gravity are frame-free)
    world_g = torch.tensor([0.0, 0.0, -1.0])
    assert torch.allclose((s["base_lin_vel"] * s["projected_gravity"]).sum(1), s["base_lin_vel_world"] @ world_g,
                          atol=1e-5)
    assert torch.allclose((s["base_ang_vel"] * s["projected_gravity"]).sum(1), s["base_ang_vel_world"] @ world_g,
                          atol=1e-5)
    assert (s["feet_contacts"] == 0).all() and (s["feet_slip_speed"] == 0).all()
    assert torch.allclose(s["feet_air_time"], torch.full((3, 4), dt))
    # fall until every foot is down: the first touch-down of each foot carries its flight time
    first = torch.full((3, 4), -1)
    for k in range(2, 40):
        backend.step(torch.zeros(3, 12))
        down = s["feet_touchdown"] > 0
        new = down & (first < 0)
        first[new] = k
        landed = new.nonzero()
        for env, foot in landed.tolist():
            assert s["feet_last_air_time"][env, foot] == pytest.approx(k * dt, abs=1e-5)
            assert s["feet_air_time"][env, foot] == 0
    assert (first > 0).all()  # every foot landed
    fall = math.sqrt(2 * 0.25 / 9.81)  # at least the time to fall the last ~0.25 m
    assert (first * dt > fall).all()
    assert (s["base_height_max"][:, 0] >= 0.7 - 1e-5).all()
