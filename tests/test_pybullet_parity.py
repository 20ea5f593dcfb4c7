"""PyBullet against MuJoCo: the same robot, actions and seed give the same named state.

Three levels, from exact to physical:

* at a reset every entry agrees to float precision (same random streams, same frames and units);
* in flight, with the joint armature set to 0 in a copy of the robot file (PyBullet has no armature), every
  entry agrees to 2e-3 after 10 policy steps of random actions (measured: 3e-4 m/s at most, in the base
  velocity) -- a wrong frame, unit or sign would be off by O(0.1-1);
* on the ground, the open-loop trot of the backend tests, on the real Go2 file: base height, pitch and foot
  contacts track each other within the tolerances below.  They are not tighter because the contact models
  differ (Bullet's rigid contact and cone friction, MuJoCo's soft contact and pyramidal cone) and MuJoCo's
  joint armature has no PyBullet counterpart, and an open-loop gait lets small differences grow.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch
from lapp_backends.mujoco import MujocoBackend
from lapp_backends.pybullet import PybulletBackend
from lapp_backends.robots import ROBOTS_DIR

from lapp_cli.spec.models import SimSpec
from lapp_cli.state import schema_for

from .test_backend_conformance import trot_action

GO2_STATE = schema_for("go2")  # the legged family's state schema, as the Go2 has it

torch.set_num_threads(1)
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
