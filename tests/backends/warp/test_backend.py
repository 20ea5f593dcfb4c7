"""The warp backend on warp's CPU device: parity with the MuJoCo backend on the same compiled model, what it
refuses, and a short real training run.  (The protocol itself is tests/backends/test_base.py's.)"""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
import torch
from lapp_backends.common import like
from lapp_backends.mujoco import MujocoBackend

from lapp_cli.spec.models import InitSpec, TerrainSpec
from lapp_cli.validate import load_task
from tests.backends.conftest import trot_action
from tests.conftest import LAPP, ROOT, SMALL, TASKS, WARP_DEVICE

pytest.importorskip("mujoco_warp", reason="the warp extra is not installed (pip install 'lapp-cli[warp]')")
from lapp_backends.warp import WarpBackend

torch.set_num_threads(1)

pytestmark = pytest.mark.xdist_group("warp_trots")


ENVS, SECONDS = 4, 1.0


def plane_sim(backend: str = "mujoco", **changes: object):
    spec = load_task(TASKS / "plane.toml", [f"sim.num_envs={ENVS}", f"sim.warp_device='{WARP_DEVICE}'",
                                            f"sim.backend='{backend}'"])
    return spec.sim.model_copy(update=changes)


@pytest.fixture(scope="module")
def trots() -> dict[str, dict[str, np.ndarray]]:
    """Both backends from the same spawns, driven by the same open-loop trot for one second."""
    out = {}
    for name, cls in (("mujoco", MujocoBackend), ("warp", WarpBackend)):
        backend = cls(plane_sim(name))
        steps = round(SECONDS / backend.dt)
        record: dict[str, list[np.ndarray]] = {k: [] for k in ("base_height", "projected_gravity", "joint_pos",
                                                                "feet_contacts")}
        for k in range(steps):
            backend.step(trot_action(k, backend.dt).repeat(ENVS, 1))
            for key in record:
                record[key].append(backend.state[key].cpu().numpy().copy())
        backend.close()
        out[name] = {k: np.stack(v) for k, v in record.items()}
    return out


@pytest.mark.integration
def test_the_same_trot_moves_the_base_and_joints_the_same_way(trots) -> None:
    mj, wp = trots["mujoco"], trots["warp"]
    assert np.abs(mj["base_height"] - wp["base_height"]).max() < 0.02  # m
    assert np.abs(mj["projected_gravity"] - wp["projected_gravity"]).max() < 0.05  # ~3 deg of tilt
    assert np.abs(mj["joint_pos"] - wp["joint_pos"]).max() < 0.1  # rad
    moved = np.abs(mj["joint_pos"][-1] - mj["joint_pos"][0]).max()
    assert moved > 0.3  # the comparison is of a real gait, not of a robot at rest


@pytest.mark.integration
def test_the_feet_touch_the_ground_on_the_same_steps(trots) -> None:
    agree = (trots["mujoco"]["feet_contacts"] > 0.5) == (trots["warp"]["feet_contacts"] > 0.5)
    assert agree.mean() >= 0.9
    assert 0.2 < trots["warp"]["feet_contacts"].mean() < 0.9  # the trot lifts feet and sets them down


def _drop_off_the_platforms(backend) -> None:
    """Every env's base over rough ground beside its tile's flat platform, feet 2 cm above the highest point
    under them, at rest; then the derived quantities and the named state at that pose."""
    terrain, rows = backend.terrain, np.arange(backend.num_envs)
    tiles = terrain.origins[rows % terrain.num_tiles]
    x, y = tiles[:, 0] + 1.9, tiles[:, 1] + 1.4  # the platform is 2 m square
    feet = [(dx, dy) for dx in (-0.2, 0.2) for dy in (-0.15, 0.15)]
    ground = np.max([terrain.height(x + dx, y + dy) for dx, dy in feet], axis=0)
    backend._qpos[:, 0:3] = like(backend._qpos, np.stack([x, y, ground + 0.34], axis=1))
    backend._qvel[:] = 0.0
    backend._settle(rows)
    backend._read(rows)


@pytest.mark.integration
@pytest.mark.parametrize("kind", ["stairs", "wave"])  # boxes on the plane (stairs, obstacles); a height field
def test_a_robot_dropped_on_rough_ground_lands_as_on_the_mujoco_backend(kind: str) -> None:
    terrain = TerrainSpec(type=kind, rows=1, cols=1, tile_size=6.0, difficulty=1.0)
    still = InitSpec(joint_pos_scale=(1.0, 1.0), base_vel=0.0)
    record: dict[str, dict[str, np.ndarray]] = {}
    for name, cls in (("mujoco", MujocoBackend), ("warp", WarpBackend)):
        backend = cls(plane_sim(name, num_envs=1, terrain=terrain, init=still))
        _drop_off_the_platforms(backend)
        assert backend.state["ground_height"][0, 0] > 0.05  # over the rough part, not the flat platform
        steps: dict[str, list[np.ndarray]] = {"base_height": [], "feet_heights": [], "feet_contacts": []}
        for _ in range(round(0.8 / backend.dt)):
            assert not backend.step(torch.zeros(1, 12)).dones.any()
            for key, values in steps.items():
                values.append(backend.state[key][0].cpu().numpy().copy())
        backend.close()
        record[name] = {k: np.stack(v) for k, v in steps.items()}
    mj, wp = record["mujoco"], record["warp"]
    assert np.abs(wp["base_height"] - mj["base_height"]).max() < 0.02  # m, over the whole landing
    assert ((wp["feet_contacts"] > 0.5) == (mj["feet_contacts"] > 0.5)).mean() >= 0.9
    assert wp["feet_contacts"].any()  # it landed on the terrain's geometry ...
    assert wp["feet_heights"].min() > -0.01  # ... where the height query says the ground is


@pytest.mark.integration
@pytest.mark.parametrize("kind", ["plane", "wave"])
def test_the_named_state_is_filled_on_the_warp_device_without_a_host_copy_per_step(kind: str) -> None:
    from tests.conftest import HostCopyCounter

    terrain = TerrainSpec(type=kind, rows=1, cols=1, tile_size=6.0, difficulty=1.0)  # wave: the ground query too
    backend = WarpBackend(plane_sim("warp", terrain=terrain))
    assert {"base_height", "feet_heights"} <= set(backend.state)  # entries that query the ground
    assert backend.fills_on_device and all(t.device == torch.device(backend.device) for t in backend.state.values())
    actions = [trot_action(k, backend.dt).repeat(ENVS, 1) for k in range(11)]
    backend.step(actions[0])  # the first step compiles what it needs
    counter = HostCopyCounter()
    with counter:
        for action in actions[1:]:
            backend.step(action)
    assert counter.total() == 0, dict(counter.calls)
    # the state is a fill of the warp arrays themselves: the base position is qpos's, read on the device
    torch.testing.assert_close(backend.state["base_pos"], backend._qpos[:, 0:3])
    np.testing.assert_allclose(backend.state["base_pos"].cpu().numpy(), backend.wdata.qpos.numpy()[:, 0:3])


class CountingWarp:
    """``mujoco_warp`` with its calls counted: a replayed graph makes none."""

    def __init__(self, inner: object) -> None:
        self.inner, self.calls = inner, 0

    def __getattr__(self, name: str) -> object:
        fn = getattr(self.inner, name)
        if not callable(fn) or isinstance(fn, type):
            return fn

        def counted(*args: object, **kwargs: object) -> object:
            self.calls += 1
            return fn(*args, **kwargs)

        return counted


@pytest.mark.integration
def test_a_recorded_step_graph_replays_the_same_physics_as_launching_every_kernel() -> None:
    sim = plane_sim("warp", randomization=plane_sim().randomization.model_copy(update={"mass_scale": (0.9, 1.1)}))
    launched, recorded = WarpBackend(sim.model_copy(update={"warp_graph": False})), WarpBackend(sim)
    actions = [trot_action(k, launched.dt).repeat(ENVS, 1) for k in range(12)]
    for backend in (launched, recorded):
        backend.step(actions[0])
        backend._mjw = CountingWarp(backend._mjw)
    for k, action in enumerate(actions[1:], start=1):
        if k == 6:  # a reset draws new masses into the per-world model rows the graph reads
            for backend in (launched, recorded):
                backend.reset(torch.tensor([1, 2]))
        for backend in (launched, recorded):
            backend.step(action)
        for key in ("base_pos", "projected_gravity", "joint_pos", "joint_vel", "feet_contacts", "torques"):
            torch.testing.assert_close(recorded.state[key], launched.state[key], rtol=1e-5, atol=1e-5, msg=key)
    assert recorded._graph is not None
    # launching every kernel calls mujoco_warp on every step; the replayed graph never does (only the reset)
    assert launched._mjw.calls >= 11 * launched.decimation
    assert recorded._mjw.calls < launched._mjw.calls / 3


@pytest.mark.integration
def test_the_shadow_hands_on_warp_follow_the_mujoco_backend_through_a_hand_over() -> None:
    from lapp_backends.warp.backend import WarpPartsBackend

    from lapp_cli.env import TaskEnv

    runs: dict[str, list[dict[str, np.ndarray]]] = {}
    for name in ("mujoco", "warp"):
        spec = load_task(TASKS / "hand_over.toml", ["sim.num_envs=2", f"sim.backend='{name}'",
                                                   f"sim.warp_device='{WARP_DEVICE}'"])
        env = TaskEnv(spec, obs_noise=False)
        assert (name == "warp") == isinstance(env.backend, WarpPartsBackend)
        draws = torch.Generator().manual_seed(1)
        runs[name] = []
        for _ in range(50):  # 1 s of random hand motion
            env.step(torch.randn(2, env.num_actions, generator=draws))
            runs[name].append({k: env.state[k].cpu().numpy().copy() for k in
                               ("joint_pos", "object_pos", "right_fingertips", "left_fingertips")})
        env.close()
    mj, wp = runs["mujoco"], runs["warp"]
    for key, tolerance in (("joint_pos", 0.01), ("object_pos", 0.005), ("right_fingertips", 0.005),
                           ("left_fingertips", 0.005)):
        assert max(np.abs(a[key] - b[key]).max() for a, b in zip(mj, wp, strict=True)) < tolerance, key
    assert np.abs(mj[-1]["joint_pos"] - mj[0]["joint_pos"]).max() > 0.3  # the hands moved ...
    assert np.abs(mj[-1]["object_pos"] - mj[0]["object_pos"]).max() > 0.02  # ... and so did the ball


@pytest.mark.e2e
def test_two_iterations_of_lapp_train_on_warp(tmp_path) -> None:
    sets = [a for item in [*SMALL, "train.iterations=2", "sim.backend='warp'", f"sim.warp_device='{WARP_DEVICE}'",
                           f"train.run_dir='{tmp_path}'"] for a in ("--set", item)]
    out = subprocess.run([LAPP, "train", "plane", *sets], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "solver iterations limit" not in out.stdout + out.stderr  # warp's per-step notices stay quiet
    (run,) = (tmp_path / "plane").iterdir()
    assert (run / "checkpoints" / "000002" / "policy.pt").is_file()
