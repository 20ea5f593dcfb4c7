"""What is particular to the MuJoCo backend: its fast solver against a resolved one, its frames against
MuJoCo's own integration, every task file stepping on it.  The protocol itself is tests/backends/test_base.py's."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from lapp_backends.mujoco import MujocoBackend
from lapp_backends.robots import load_robot

from lapp_cli.spec.models import SimSpec
from lapp_cli.validate import load_task
from tests.conftest import ROOT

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


@pytest.mark.integration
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


@pytest.mark.integration
def test_base_velocities_are_in_their_documented_frames() -> None:
    """World linear and body angular velocity, checked against MuJoCo's own integration in flight (the
    frame-free checks and the flight bookkeeping are in tests/backends/test_base.py)."""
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


TASKS = sorted((ROOT / "tasks").glob("*.toml"))


@pytest.mark.unit
def test_there_are_task_files() -> None:
    assert TASKS, "tasks/*.toml is empty"


@pytest.mark.integration
@pytest.mark.parametrize("path", TASKS, ids=[p.stem for p in TASKS])
def test_task_runs_fifty_random_steps(path: Path) -> None:
    spec = load_task(path, ["sim.num_envs=8"])
    backend = MujocoBackend(spec.sim)
    gen = torch.Generator().manual_seed(0)
    for _ in range(50):
        result = backend.step(torch.randn(8, backend.num_actions, generator=gen))
        assert result.info["nan_resets"] == 0
        backend.reset(result.dones)
    for name, tensor in backend.state.items():
        assert torch.isfinite(tensor).all(), name
    backend.close()
