"""One conformance suite for every simulator backend: the built-ins, any installed through the
``lapp.simulators`` entry-point group, and a tiny third-party package installed from a temp dir here.

Each test runs through the Backend protocol only.  Where a test must reach into the simulator (break an env,
lay a robot on its back, read the masses it simulates) it goes through a ``Poke`` for the backend's simulator;
a backend without one skips those tests.  What is particular to one simulator (its contact model, its URDF,
its clients) stays in that backend's own test folder (tests/backends/<sim>/).
"""

from __future__ import annotations

import inspect
import math
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from lapp_backends import GROUP, available, load_backend_class
from lapp_backends.base import Backend
from lapp_backends.common import default_pose
from lapp_backends.robots import load_robot

from lapp_cli.spec import SpecError
from lapp_cli.spec.models import SimSpec
from lapp_cli.state import schema_for
from tests.backends.conftest import trot_action

torch.set_num_threads(1)


GO2_STATE = schema_for("go2")  # the legged family's state schema, as the Go2 has it
STILL_START = {"joint_pos_scale": (1.0, 1.0), "base_vel": 0.0}  # exactly the default pose, at rest
THIRD_PARTY = "conformance_toysim"  # the backend the temp-dir package below declares
# what a backend's physics is allowed to differ in (the bookkeeping is held to the same bounds everywhere)
SETTLE_PTP = {"pybullet": 0.02}  # base-height wobble in the last standing second: Bullet's rigid contacts
TROT_SECONDS = {"pybullet": 6.0}  # Bullet keeps both pairs down a little longer at each touch-down


# ---------------------------------------------------------------- the backends under test
def write_third_party_package(site: Path) -> None:
    """A separately installed package that declares a backend by entry point (a renamed MuJoCo backend)."""
    pkg = site / "conformance_toysim"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(
        "from lapp_backends.mujoco import MujocoBackend\n\n\n"
        "class ToySim(MujocoBackend):\n"
        "    name = 'toysim'\n", encoding="utf-8")
    dist = site / "conformance_toysim-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: conformance-toysim\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{GROUP}]\n{THIRD_PARTY} = conformance_toysim:ToySim\n")


@pytest.fixture(scope="session")
def third_party_site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    site = tmp_path_factory.mktemp("site")
    write_third_party_package(site)
    return site


BACKENDS = sorted(set(available()) | {THIRD_PARTY})


@pytest.fixture(params=BACKENDS)
def make(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch,
         third_party_site: Path) -> Iterator[Callable[..., Any]]:
    """``make(sim)`` builds the backend under test, found by name as ``lapp train`` finds it; closed after."""
    name = request.param
    if name == THIRD_PARTY:
        monkeypatch.syspath_prepend(str(third_party_site))
        assert available()[name] == "conformance_toysim:ToySim"  # found through its entry point
    cls = load_backend_class(name)
    built: list[Any] = []

    def build(sim: SimSpec, **kwargs: Any) -> Any:
        try:
            built.append(cls(sim, **kwargs))
        except SpecError as exc:  # a feature this backend refuses up front, by the key (e.g. warp's terrains)
            pytest.skip(f"{name}: {exc}")
        return built[-1]

    build.cls = cls  # type: ignore[attr-defined]

    build.backend_name = name  # type: ignore[attr-defined]
    yield build
    for backend in built:
        backend.close()


@pytest.mark.unit
def test_the_third_party_package_is_discovered_in_a_fresh_interpreter(third_party_site: Path) -> None:
    import subprocess

    code = (f"import lapp_backends; cls = lapp_backends.load_backend_class({THIRD_PARTY!r}); "
            "print(cls.__module__, cls.name, cls.device)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": str(third_party_site), "PATH": str(Path(sys.executable).parent)})
    assert out.stdout.strip() == "conformance_toysim toysim cpu", out.stderr


# ---------------------------------------------------------------- reaching into a simulator
class Poke:
    """Simulator-side access the protocol does not give: what a test needs to set up a situation."""

    def __init__(self, backend: Any) -> None:
        self.backend = backend

    def joint_pos(self) -> np.ndarray: ...
    def break_env(self, env: int) -> None: ...  # a NaN in the simulator state
    def explode_env(self, env: int) -> None: ...  # a huge base velocity
    def lay_on_back(self, env: int) -> None: ...  # base on the ground, upside down
    def total_masses(self) -> np.ndarray: ...


class MujocoPoke(Poke):
    def joint_pos(self) -> np.ndarray:
        return self.backend.batch.bind("qpos")[:, 7:]

    def break_env(self, env: int) -> None:
        self.backend.batch.bind("qvel")[env, 8] = np.nan

    def explode_env(self, env: int) -> None:
        self.backend.batch.bind("qvel")[env, 0] = 1e6

    def lay_on_back(self, env: int) -> None:
        b = self.backend
        qpos = b.batch.bind("qpos")
        b.batch.reset([env], stage=0)
        qpos[env, 2], qpos[env, 3:7] = 0.05, (0.0, 1.0, 0.0, 0.0)
        qpos[env, 7:] = b.default_joint_pos
        b.batch.forward([env])

    def total_masses(self) -> np.ndarray:
        return self.backend.batch.expand("body_mass").sum(axis=1)


class PybulletPoke(Poke):
    def _body(self, env: int) -> tuple[int, int]:
        b = self.backend
        return b.clients[b.client_of[env]], int(b.bodies[env])

    def joint_pos(self) -> np.ndarray:
        import pybullet as p

        rows = []
        for env in range(self.backend.num_envs):
            cid, body = self._body(env)
            rows.append([js[0] for js in p.getJointStates(body, self.backend.layout.joints, physicsClientId=cid)])
        return np.array(rows)

    def break_env(self, env: int) -> None:
        import pybullet as p

        cid, body = self._body(env)
        p.resetJointState(body, self.backend.layout.joints[2], -1.5, float("nan"), physicsClientId=cid)

    def explode_env(self, env: int) -> None:
        import pybullet as p

        cid, body = self._body(env)
        p.resetBaseVelocity(body, [1e4, 0, 0], [0, 0, 0], physicsClientId=cid)

    def lay_on_back(self, env: int) -> None:
        b = self.backend
        x, y = b.state["base_pos"][env, :2].tolist()
        b._place(np.array([env]), np.array([[x, y, 0.05]]), np.array([[0.0, 1.0, 0.0, 0.0]]),
                 b.default_joint_pos[None], np.zeros((1, 3)), np.zeros((1, 3)))

    def total_masses(self) -> np.ndarray:
        import pybullet as p

        out = []
        for env in range(self.backend.num_envs):
            cid, body = self._body(env)
            out.append(sum(p.getDynamicsInfo(body, link, physicsClientId=cid)[0]
                           for link in range(-1, self.backend.layout.num_links)))
        return np.array(out)


class WarpPoke(Poke):
    """Through the backend's torch views of the warp arrays (the device arrays themselves)."""

    def joint_pos(self) -> np.ndarray:
        return self.backend._qpos[:, 7:].cpu().numpy()

    def break_env(self, env: int) -> None:
        self.backend._qvel[env, 8] = float("nan")

    def explode_env(self, env: int) -> None:
        self.backend._qvel[env, 0] = 1e6

    def lay_on_back(self, env: int) -> None:
        b = self.backend
        b._qpos[env, 2] = 0.05
        b._qpos[env, 3:7] = torch.tensor([0.0, 1.0, 0.0, 0.0])
        b._qpos[env, 7:] = torch.as_tensor(b.default_joint_pos, dtype=b._qpos.dtype)
        b._qvel[env] = 0.0
        b._quietly(b._mjw.forward, b.wmodel, b.wdata)

    def total_masses(self) -> np.ndarray:
        masses = self.backend.wmodel.body_mass.numpy()  # one row shared by all worlds, or one per world
        return np.broadcast_to(masses.sum(axis=1), (self.backend.num_envs,))


def poke(backend: Any) -> Poke:
    """The poke for the backend's simulator; skips the test for a backend the suite cannot reach into."""
    from lapp_backends.mujoco import MujocoBackend
    from lapp_backends.pybullet import PybulletBackend

    if type(backend).__name__ == "WarpBackend":  # a MujocoBackend subclass without mujoco.batch
        return WarpPoke(backend)
    for cls, kind in ((MujocoBackend, MujocoPoke), (PybulletBackend, PybulletPoke)):
        if isinstance(backend, cls):
            return kind(backend)
    pytest.skip(f"no simulator access for {type(backend).__name__}")


# ---------------------------------------------------------------- the protocol and the named state
@pytest.mark.integration
def test_backend_follows_the_protocol(make: Callable[..., Any]) -> None:
    backend = make(SimSpec(num_envs=2))
    assert isinstance(backend, Backend)
    assert backend.dt == pytest.approx(0.02)
    assert backend.num_actions == 12
    assert backend.device == "cpu"
    assert all(v.device == torch.device(backend.device) for v in backend.state.values())
    ground = backend.ground_height(torch.zeros(3), torch.zeros(3))
    assert ground.shape == (3,) and ground.dtype == torch.float32


@pytest.mark.integration
def test_every_named_state_entry_has_its_documented_shape(make: Callable[..., Any]) -> None:
    backend = make(SimSpec(num_envs=5))
    for _ in range(3):
        backend.step(torch.randn(5, 12) * 0.3)
    assert set(backend.state) == set(GO2_STATE)
    for name, var in GO2_STATE.items():
        tensor = backend.state[name]
        assert tensor.shape == (5, *var.shape), name
        assert tensor.dtype == torch.float32 and tensor.device.type == "cpu", name
        assert torch.isfinite(tensor).all(), name
    s = backend.state
    # spot checks of units and frames against the raw simulator state
    assert torch.allclose(s["base_height"][:, 0] + s["ground_height"][:, 0], s["base_pos"][:, 2])
    assert torch.allclose(s["projected_gravity"].norm(dim=1), torch.ones(5))
    assert torch.allclose(s["time"][:, 0], torch.full((5,), 0.06))
    assert torch.equal(s["actions"] != 0, torch.ones(5, 12, dtype=torch.bool))
    limit = torch.tensor([j.torque_limit for j in load_robot().actuated_joints], dtype=torch.float32)
    assert (s["torques"].abs() <= limit + 1e-4).all()
    assert torch.allclose(s["joint_pos"], torch.from_numpy(poke(backend).joint_pos()).float())


@pytest.mark.integration
def test_state_is_updated_in_place(make: Callable[..., Any]) -> None:
    backend = make(SimSpec(num_envs=2))
    views = dict(backend.state)
    before = views["base_pos"].clone()
    backend.step(torch.zeros(2, 12))
    assert all(backend.state[k] is v for k, v in views.items())
    assert not torch.equal(views["base_pos"], before)


# ---------------------------------------------------------------- standing and walking
@pytest.mark.integration
def test_stands_three_seconds_at_the_default_pose(make: Callable[..., Any]) -> None:
    backend = make(SimSpec(num_envs=3, init=STILL_START))
    zeros, heights = torch.zeros(3, 12), []
    for _ in range(round(3.0 / backend.dt)):
        result = backend.step(zeros)
        assert not result.dones.any(), "a still robot must neither fall nor time out"
        heights.append(backend.state["base_height"][:, 0].numpy().copy())
    last = np.array(heights[-50:])  # the last second
    assert last.min() > 0.22 and last.max() < 0.36
    assert np.ptp(last, axis=0).max() < SETTLE_PTP.get(make.backend_name, 0.01)  # settled, not bouncing
    s = backend.state
    assert (s["feet_contacts"] == 1).all()
    assert s["time"][0, 0] == pytest.approx(3.0)
    assert -s["feet_heights"].min() < 0.002  # the feet barely sink
    weight = load_robot().total_mass * 9.81
    assert s["feet_contact_forces"][0, :, 2].sum() == pytest.approx(weight, rel=0.03)


@pytest.mark.integration
def test_each_env_stands_on_the_feet_with_its_own_randomised_weight(make: Callable[..., Any]) -> None:
    backend = make(SimSpec(num_envs=4, init=STILL_START, randomization={"mass_scale": (0.85, 1.0)}))
    for _ in range(round(2.0 / backend.dt)):  # settled, as the standing test above
        assert not backend.step(torch.zeros(4, 12)).dones.any()
    weights = poke(backend).total_masses() * 9.81
    assert np.ptp(weights) > 0.5 * 9.81  # the draws differ by more than half a kilogram
    carried = backend.state["feet_contact_forces"][:, :, 2].sum(dim=1).numpy()
    assert carried == pytest.approx(weights, rel=0.03)  # the simulated masses, not the model's own


@pytest.mark.integration
def test_open_loop_trot_walks_forward_on_alternating_diagonals(make: Callable[..., Any]) -> None:
    backend = make(SimSpec(num_envs=1, init=STILL_START, commands={"lin_vel_x": (0.0, 0.0)}))
    start = backend.state["base_pos"][0].clone()
    contacts = []
    for k in range(round(TROT_SECONDS.get(make.backend_name, 4.0) / backend.dt)):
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


# ---------------------------------------------------------------- resets, failures, episodes
def _random_spec(num_envs: int) -> SimSpec:
    return SimSpec(num_envs=num_envs, seed=3,
                   randomization={"friction": (0.5, 1.25), "added_mass": (-0.5, 1.0), "mass_scale": (0.9, 1.1),
                                  "push_interval_s": 0.1, "push_vel": 0.3},
                   commands={"resample_s": 0.2})


@pytest.mark.integration
def test_resetting_some_envs_leaves_the_others_bit_identical(make: Callable[..., Any]) -> None:
    a, b = make(_random_spec(6)), make(_random_spec(6))
    gen = torch.Generator().manual_seed(0)
    for k in range(30):
        actions = torch.randn(6, 12, generator=gen) * 0.3
        ra, rb = a.step(actions), b.step(actions)
        if k == 10:
            a.reset(torch.tensor([1, 4]))
        a.reset(ra.dones)
        b.reset(rb.dones)
    others = [0, 2, 3, 5]
    for name in GO2_STATE:
        assert torch.equal(a.state[name][others], b.state[name][others]), name
    assert not torch.equal(a.state["base_pos"][[1, 4]], b.state["base_pos"][[1, 4]])


@pytest.mark.integration
def test_the_same_seed_gives_the_same_episodes(make: Callable[..., Any]) -> None:
    a, b = make(_random_spec(3)), make(_random_spec(3))
    for name in GO2_STATE:
        assert torch.equal(a.state[name], b.state[name]), name
    other = make(_random_spec(3).model_copy(update={"seed": 4}))
    assert not torch.equal(a.state["command"], other.state["command"])


@pytest.mark.integration
def test_a_backend_told_what_the_task_reads_keeps_only_that_with_the_same_values(make: Callable[..., Any]) -> None:
    assert "reads" in inspect.signature(make.cls).parameters  # type: ignore[attr-defined]
    reads = ["joint_pos", "feet_last_air_time", "base_height_max"]
    full, part = make(_random_spec(3)), make(_random_spec(3), reads=reads)
    kept = GO2_STATE.closure(reads)
    assert set(part.state) == set(kept) == {"joint_pos", "feet_last_air_time", "feet_air_time", "feet_touchdown",
                                            "feet_contacts", "base_height_max", "base_height", "actions",
                                            "command"}
    torch.manual_seed(0)
    for _ in range(20):
        action = torch.randn(3, 12) * 0.5
        done = full.step(action).dones
        assert torch.equal(part.step(action).dones, done)
        full.reset(done), part.reset(done)
        for name in kept:
            assert torch.equal(part.state[name], full.state[name]), name


@pytest.mark.integration
def test_an_injected_nan_resets_exactly_that_env(make: Callable[..., Any]) -> None:
    backend = make(SimSpec(num_envs=4))
    sim = poke(backend)
    backend.step(torch.zeros(4, 12))
    sim.break_env(2)
    sim.explode_env(3)
    result = backend.step(torch.zeros(4, 12))
    assert result.terminated.tolist() == [False, False, True, True]
    assert result.info["nan_resets"] == 2
    assert all(torch.isfinite(v).all() for v in backend.state.values())
    backend.reset(result.dones)
    for _ in range(40):
        result = backend.step(torch.zeros(4, 12))
        assert result.info["nan_resets"] == 0 and not result.dones.any()
    # every robot, the NaN one included, still stands on the ground (PyBullet: collision detection survived)
    assert (backend.state["base_height"][:, 0] > 0.2).all()
    assert (backend.state["feet_contacts"] == 1).all()


@pytest.mark.integration
def test_time_out_is_reported_apart_from_termination(make: Callable[..., Any]) -> None:
    backend = make(SimSpec(num_envs=2, episode_length_s=0.1, init=STILL_START))
    flags = [backend.step(torch.zeros(2, 12)) for _ in range(5)]
    assert [bool(r.time_outs.all()) for r in flags] == [False] * 4 + [True]
    assert not any(r.terminated.any() for r in flags)


@pytest.mark.integration
def test_commands_are_sampled_from_the_ranges_and_resampled(make: Callable[..., Any]) -> None:
    sim = SimSpec(num_envs=16, commands={"lin_vel_x": (0.5, 1.5), "lin_vel_y": (-0.3, 0.3),
                                         "ang_vel_yaw": (-1.0, 0.0), "resample_s": 0.1})
    backend = make(sim)
    first = backend.state["command"].clone()
    lo, hi = torch.tensor([0.5, -0.3, -1.0]), torch.tensor([1.5, 0.3, 0.0])
    assert ((first >= lo) & (first <= hi)).all()
    for _ in range(4):
        backend.step(torch.zeros(16, 12))
    assert torch.equal(backend.state["command"], first)
    backend.step(torch.zeros(16, 12))  # 5 policy steps = 0.1 s
    assert not torch.equal(backend.state["command"], first)
    assert ((backend.state["command"] >= lo) & (backend.state["command"] <= hi)).all()


@pytest.mark.integration
def test_air_starts_and_randomised_mass(make: Callable[..., Any]) -> None:
    sim = SimSpec(num_envs=32, randomization={"air_start_fraction": 0.5, "air_start_height": (0.8, 1.0),
                                              "air_start_pitch": (0.3, 0.5), "mass_scale": (0.8, 0.9),
                                              "added_mass": (1.0, 2.0)})
    backend = make(sim)
    height = backend.state["base_height"][:, 0]
    air = height > 0.7
    assert 4 <= int(air.sum()) <= 28
    assert ((height[air] >= 0.8) & (height[air] <= 1.0)).all()
    pitch = backend.state["base_rpy"][air, 1]
    assert ((pitch >= 0.3 - 1e-6) & (pitch <= 0.5 + 1e-6)).all()
    masses = poke(backend).total_masses()
    total = load_robot().total_mass
    assert (masses >= 0.8 * total + 1.0 - 1e-9).all() and (masses <= 0.9 * total + 2.0 + 1e-9).all()
    assert np.unique(masses).size == 32


@pytest.mark.integration
def test_base_contact_terminates_and_thigh_contact_counts(make: Callable[..., Any]) -> None:
    backend = make(SimSpec(num_envs=2, init=STILL_START))
    poke(backend).lay_on_back(0)  # base on the ground -> terminated on the next step
    result = backend.step(torch.zeros(2, 12))
    assert result.terminated.tolist() == [True, False]
    assert backend.state["base_contact"][0, 0] == 1 and backend.state["base_contact"][1, 0] == 0
    # crouch fully (base contact not terminal here): the thighs and calves come down on the ground
    sim = SimSpec(num_envs=1, init=STILL_START, termination={"base_contact": False})
    backend = make(sim)
    crouch = (np.tile([0.0, 1.2, -2.7], 4) - default_pose(load_robot(), sim.init.default_joint_pos)) / 0.25
    seen = []
    for _ in range(60):
        result = backend.step(torch.tensor(crouch, dtype=torch.float32)[None])
        assert not result.terminated.any()
        seen.append((backend.state["collisions"][0, 0].item(), backend.state["base_contact"][0, 0].item()))
    assert seen[0] == (0.0, 0.0)
    assert max(c for c, _ in seen) >= 2 and max(b for _, b in seen) == 1.0


@pytest.mark.integration
def test_flight_bookkeeping(make: Callable[..., Any]) -> None:
    sim = SimSpec(num_envs=3, init={"joint_pos_scale": (1.0, 1.0)},
                  randomization={"air_start_fraction": 1.0, "air_start_height": (0.7, 0.7),
                                 "air_start_pitch": (-0.4, 0.4)})
    backend = make(sim)
    s, dt = backend.state, backend.dt
    backend.step(torch.zeros(3, 12))
    assert (s["feet_contacts"] == 0).all() and (s["feet_slip_speed"] == 0).all()
    assert torch.allclose(s["feet_air_time"], torch.full((3, 4), dt))
    # the same vectors agree across frames (dot products with gravity are frame-free)
    world_g = torch.tensor([0.0, 0.0, -1.0])
    assert torch.allclose((s["base_lin_vel"] * s["projected_gravity"]).sum(1), s["base_lin_vel_world"] @ world_g,
                          atol=1e-5)
    assert torch.allclose((s["base_ang_vel"] * s["projected_gravity"]).sum(1), s["base_ang_vel_world"] @ world_g,
                          atol=1e-5)
    # fall until every foot is down: the first touch-down of each foot carries its flight time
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
    # the fall from the 0.7 m air start is no jump: the highest point counts from the landing on
    assert (s["base_height_max"][:, 0] < 0.55).all()
    assert (s["base_height_max"][:, 0] >= s["base_height"][:, 0] - 1e-6).all()
