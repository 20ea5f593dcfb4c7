"""Each env-reward term on a hand-built state equals its formula, computed independently with numpy; and a
flip the rewards can see.

The flip: scripted turns of the Go2's free joint in MuJoCo, read through the backend's own fill and
bookkeeping, against the backflip task's reward terms and the ``backflip_rotation`` metric.  Each env turns
the base about one body axis at a constant rate from a fixed start orientation, sampled at the policy dt:
the state is what ``MujocoBackend`` fills from the written ``qpos``/``qvel`` (no physics step, so the
motion is exactly the scripted one).
"""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch
from lapp_backends.mujoco import MujocoBackend

from lapp_cli.metrics.library import episode_metric
from lapp_cli.rewards import REWARD_TERMS
from lapp_cli.rewards.compose import RewardComposer
from lapp_cli.spec.models import RewardTermSpec
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task
from tests.conftest import TASKS, built_in

torch.set_num_threads(1)


GO2_STATE = schema_for("go2")  # the legged family's state schema, as the Go2 has it
HANDS_STATE = schema_for("shadow_hands")  # the bimanual family's, as the two Shadow Hands have it
STATE = {**HANDS_STATE, **GO2_STATE}  # the legged entries where both families have a name

N = 64


def random_state(seed: int = 0) -> dict[str, np.ndarray]:
    """Every state variable filled with values that exercise both sides of each term's conditions."""
    rng = np.random.default_rng(seed)
    s = {name: rng.normal(size=(N, *v.shape)).astype(np.float32) for name, v in STATE.items()}
    for name in ("feet_contacts", "feet_touchdown", "base_contact"):
        s[name] = (rng.random(s[name].shape) < 0.5).astype(np.float32)
    s["collisions"] = rng.integers(0, 5, size=(N, 1)).astype(np.float32)
    s["feet_last_air_time"] = rng.uniform(0.0, 1.0, size=(N, 4)).astype(np.float32)
    s["joint_limit_violation"] = np.abs(s["joint_limit_violation"]) * (rng.random((N, 12)) < 0.3)
    s["base_height"] = rng.uniform(0.1, 0.6, size=(N, 1)).astype(np.float32)
    s["base_ang_vel"][:, 1] *= 6.0  # pitch rates beyond both clamp limits
    s["command"][: N // 4, :2] *= 0.01  # some commands below min_command
    f = rng.uniform(0, 10, size=(N, 4, 3)).astype(np.float32)
    f[..., 2] = rng.uniform(0, 2, size=(N, 4))
    s["feet_contact_forces"] = f
    g = rng.normal(size=(N, 3))
    s["projected_gravity"] = (g / np.linalg.norm(g, axis=1, keepdims=True)).astype(np.float32)
    step = rng.normal(scale=0.1, size=(N, 3)).astype(np.float32)
    s["last_projected_gravity"] = s["projected_gravity"] + step
    s["base_rpy"] = rng.uniform(-np.pi, np.pi, size=(N, 3)).astype(np.float32)
    s["last_base_rpy"] = rng.uniform(-np.pi, np.pi, size=(N, 3)).astype(np.float32)
    return s


class OnlyRequired(dict):
    """A state that refuses any entry a term did not declare in ``requires``."""

    def __init__(self, state: dict[str, torch.Tensor], allowed: tuple[str, ...]) -> None:
        super().__init__({k: state[k] for k in allowed})
        self.allowed = allowed

    def __missing__(self, key: str) -> torch.Tensor:
        raise AssertionError(f"term read {key!r} but declared only {self.allowed}")


def evaluate(name: str, s: dict[str, np.ndarray], **params) -> np.ndarray:
    entry = REWARD_TERMS.get(name)
    state = OnlyRequired({k: torch.from_numpy(v.copy()) for k, v in s.items()}, entry.requires)
    out = entry.fn(state, **entry.resolve_params(params))
    assert out.shape == (N,), name
    assert out.dtype == torch.float32, name
    return out.numpy().astype(np.float64)


def relu(x):
    return np.maximum(x, 0.0)


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def expected_gravity_rotation(s, pos=20.0, neg=2.0):
    g, last = s["projected_gravity"].astype(np.float64), s["last_projected_gravity"].astype(np.float64)
    d = g[:, 0] - last[:, 0]
    desired = np.where(g[:, 2] < 0, -1.0, 1.0)
    return np.where(desired * d > 0, pos * np.abs(d), -neg * np.abs(d))


def expected_pitch_rate(s, lo=-7.0, hi=5.0, pos=0.1):
    r = np.clip(s["base_ang_vel"][:, 1].astype(np.float64), lo, hi)
    return np.where(r < 0, -r, -pos * r)


# name -> (params, expected from the numpy state)
FORMULAS = {
    "tracking_lin_vel": ({"sigma": 0.2}, lambda s: np.exp(
        -((s["command"][:, :2] - s["base_lin_vel"][:, :2]) ** 2).sum(1) / 0.2)),
    "tracking_ang_vel": ({"sigma": 0.1}, lambda s: np.exp(
        -(s["command"][:, 2] - s["base_ang_vel"][:, 2]) ** 2 / 0.1)),
    "lin_vel_z": ({}, lambda s: s["base_lin_vel"][:, 2] ** 2),
    "ang_vel_xy": ({}, lambda s: s["base_ang_vel"][:, 0] ** 2 + s["base_ang_vel"][:, 1] ** 2),
    "ang_vel_x": ({}, lambda s: s["base_ang_vel"][:, 0] ** 2),
    "ang_vel_z": ({}, lambda s: s["base_ang_vel"][:, 2] ** 2),
    "orientation": ({}, lambda s: s["projected_gravity"][:, 0] ** 2 + s["projected_gravity"][:, 1] ** 2),
    "gravity_xy": ({}, lambda s: s["projected_gravity"][:, 0] ** 2 + s["projected_gravity"][:, 1] ** 2),
    "gravity_y": ({}, lambda s: s["projected_gravity"][:, 1] ** 2),
    "torques": ({}, lambda s: (s["torques"] ** 2).sum(1)),
    "dof_acc": ({}, lambda s: (s["joint_acc"] ** 2).sum(1)),
    "action_rate": ({}, lambda s: ((s["actions"] - s["last_actions"]) ** 2).sum(1)),
    "dof_pos_limits": ({}, lambda s: s["joint_limit_violation"].sum(1)),
    "feet_air_time": ({"offset": 0.4},
                      lambda s: ((s["feet_last_air_time"] - 0.4) * s["feet_touchdown"]).sum(1)
                      * (np.hypot(s["command"][:, 0], s["command"][:, 1]) > 0.1)),
    "collision": ({}, lambda s: s["collisions"][:, 0]),
    "base_ground_contact": ({}, lambda s: s["base_contact"][:, 0]),
    "base_height_exp": ({"target": 0.3, "temperature": 4.0},
                        lambda s: np.exp(-4.0 * np.abs(s["base_height"][:, 0] - 0.3))),
    "base_height_sq": ({"target": 0.3}, lambda s: (s["base_height"][:, 0] - 0.3) ** 2),
    "height_max": ({}, lambda s: s["base_height_max"][:, 0]),
    "stumble": ({}, lambda s: ((np.hypot(s["feet_contact_forces"][..., 0],
                                         s["feet_contact_forces"][..., 1]) > 5)
                               & (np.abs(s["feet_contact_forces"][..., 2]) < 1)).sum(1)),
    "diag_sync": ({}, lambda s: ((s["feet_contacts"][:, 0] == s["feet_contacts"][:, 3])
                                 & (s["feet_contacts"][:, 1] == s["feet_contacts"][:, 2]))),
    "foot_usage_lack": ({}, lambda s: 4 - s["feet_contacts"].sum(1)),
    "roll_rate_sq": ({}, lambda s: s["base_ang_vel_world"][:, 0] ** 2),
    "yaw_rate_sq": ({}, lambda s: s["base_ang_vel_world"][:, 2] ** 2),
    "roll_sq": ({}, lambda s: s["base_rpy"][:, 0] ** 2),
    "pitch_sq": ({}, lambda s: s["base_rpy"][:, 1] ** 2),
    "yaw_sq": ({}, lambda s: s["base_rpy"][:, 2] ** 2),
    "flip_roll_sq": ({}, lambda s: s["base_flip_rpy"][:, 0] ** 2),
    "flip_yaw_sq": ({}, lambda s: s["base_flip_rpy"][:, 2] ** 2),
    "lin_vel_z_world_sq": ({}, lambda s: s["base_lin_vel_world"][:, 2] ** 2),
    "lin_vel_x_forward_sq": ({}, lambda s: relu(s["base_lin_vel_world"][:, 0]) ** 2),
    "pitch_rate": ({}, expected_pitch_rate),
    "pitch_progress": ({}, lambda s: relu(wrap(s["base_rpy"][:, 1].astype(np.float64)
                                               - s["last_base_rpy"][:, 1]))),
    "flip_progress": ({"max_turn": 0.5},  # a floor inside the samples' spread, so the cap is exercised
                      lambda s: relu(np.maximum(s["last_base_pitch_unwrapped"][:, 0], -0.5)
                                     - np.maximum(s["base_pitch_unwrapped"][:, 0], -0.5))),
    "flip_overturn": ({"max_turn": 0.5},  # a ceiling inside the samples' spread: only the turn past it counts
                      lambda s: relu(np.minimum(s["last_base_pitch_unwrapped"][:, 0], -0.5)
                                     - np.minimum(s["base_pitch_unwrapped"][:, 0], -0.5))),
    "flip_landed": ({"turn": 1.0, "margin": 0.2, "threshold": 0.0, "min_feet": 2},
                    lambda s: ((s["base_pitch_unwrapped"][:, 0] <= -0.8) & (s["projected_gravity"][:, 2] < 0.0)
                               & (s["feet_contacts"].sum(1) >= 2))),
    "gravity_rotation": ({}, expected_gravity_rotation),
    # the manipulation tasks' (the appendix's Hand Over, Swing Cup and Kettle rewards)
    "goal_proximity": ({"scale": 3.0}, lambda s: np.exp(-3.0 * s["object_goal_distance"][:, 0])),
    "catch_as_written": ({"weight": 2.0, "temperature": 4.0}, lambda s: np.exp(
        -2.0 * np.linalg.norm(s["goal_pos"] - s["object_lin_vel"], axis=1) / 4.0)),
    "fingertip_touch_penalty": ({"threshold": 0.5, "penalty_weight": 2.0}, lambda s: np.exp(
        -30.0 * np.linalg.norm(s["goal_pos"] - s["object_lin_vel"], axis=1) / 0.5) * 0.5 / (1.0 + np.exp(
            -2.0 * ((s["right_tips_to_object"] < 0.5).sum(1) + (s["left_tips_to_object"] < 0.5).sum(1))))),
    "handle_grasp": ({"temperature": 0.5}, lambda s: np.exp(-0.5 * s["right_palm_to_right_handle"][:, 0])
                     + np.exp(-0.5 * s["left_palm_to_left_handle"][:, 0]) - 1.0),
    "cup_orientation_gap": ({"goal_yaw": 0.7}, lambda s: 1.0 - (
        s["object_quat"] @ np.array([math.cos(0.35), 0.0, 0.0, math.sin(0.35)])) ** 2),
    "object_speed": ({}, lambda s: np.linalg.norm(s["object_lin_vel"], axis=1)),
    "spout_proximity": ({"temperature": 2.0}, lambda s: np.exp(-s["spout_to_container"][:, 0] / 2.0)),
    "kettle_grip": ({"temperature": 2.0}, lambda s: np.exp(-s["left_forefinger_to_handle"][:, 0] / 2.0)),
    "container_grip": ({"temperature": 2.0}, lambda s: np.exp(-s["right_forefinger_to_container"][:, 0] / 2.0)),
    "spout_over_container": ({"threshold": 0.0}, lambda s: (s["spout_to_container"][:, 0] < 0.0).astype(float)),
}


@pytest.mark.unit
def test_every_registered_term_has_a_formula_test():
    assert set(built_in(REWARD_TERMS)) == set(FORMULAS)


@pytest.mark.unit
@pytest.mark.parametrize("name", sorted(FORMULAS))
def test_term_matches_formula(name):
    params, formula = FORMULAS[name]
    for seed in (0, 1):
        s = random_state(seed)
        np.testing.assert_allclose(evaluate(name, s, **params), formula(s).astype(np.float64),
                                   rtol=2e-5, atol=2e-5, err_msg=name)


@pytest.mark.unit
def test_requires_name_state_variables():
    for name, entry in built_in(REWARD_TERMS).items():
        assert entry.requires, name
        assert set(entry.requires) <= set(GO2_STATE) or set(entry.requires) <= set(HANDS_STATE), name
        assert entry.doc, name


@pytest.mark.unit
def test_defaults_are_the_papers():
    def params(name):
        return REWARD_TERMS.get(name).params

    assert params("feet_air_time") == {"offset": 0.5, "min_command": 0.1}
    assert params("base_height_exp") == {"target": 0.34, "temperature": 5.0}
    assert params("base_height_sq") == {"target": 0.34}
    assert params("pitch_rate") == {"min_rate": -7.0, "max_rate": 5.0, "positive_scale": 0.1, "max_turn": math.inf}
    assert params("gravity_rotation") == {"positive_scale": 20.0, "negative_scale": 2.0, "max_turn": math.inf}
    assert params("stumble") == {"horizontal_min": 5.0, "vertical_max": 1.0}


def one_env(**entries) -> dict[str, torch.Tensor]:
    return {k: torch.tensor([v], dtype=torch.float32) for k, v in entries.items()}


@pytest.mark.unit
def test_feet_air_time_hand_cases():
    fn = REWARD_TERMS.get("feet_air_time").fn
    # FL lands after 0.8 s, RR after 0.3 s, FR/RL in the air (their stale flight times must not count).
    base = {"feet_touchdown": [1, 0, 0, 1], "feet_last_air_time": [0.8, 2.0, 2.0, 0.3]}
    moving = one_env(command=[1.0, 0.0, 0.0], **base)
    assert fn(moving, offset=0.5, min_command=0.1).item() == pytest.approx((0.8 - 0.5) + (0.3 - 0.5))
    standing = one_env(command=[0.05, 0.05, 1.0], **base)
    assert fn(standing, offset=0.5, min_command=0.1).item() == 0.0


@pytest.mark.unit
def test_stumble_hand_cases():
    fn = REWARD_TERMS.get("stumble").fn
    forces = [[4.0, 3.0, 0.5],   # |F_xy| = 5.0, not above 5: no
              [4.0, 3.1, 0.5],   # above 5 while unloaded: yes
              [10.0, 0.0, 1.0],  # loaded to 1 N: no
              [0.0, -6.0, -0.9]]  # pulled sideways, |F_z| < 1: yes
    assert fn(one_env(feet_contact_forces=forces), horizontal_min=5.0, vertical_max=1.0).item() == 2.0


@pytest.mark.unit
def test_gait_terms_hand_cases():
    sync, lack = REWARD_TERMS.get("diag_sync").fn, REWARD_TERMS.get("foot_usage_lack").fn
    trot = one_env(feet_contacts=[1, 0, 0, 1])
    bound = one_env(feet_contacts=[1, 1, 0, 0])
    assert sync(trot).item() == 1.0 and sync(bound).item() == 0.0
    assert lack(trot).item() == 2.0 and lack(one_env(feet_contacts=[0, 0, 0, 0])).item() == 4.0


@pytest.mark.unit
def test_backflip_terms_hand_cases():
    rate = REWARD_TERMS.get("pitch_rate").fn
    kw = {"min_rate": -7.0, "max_rate": 5.0, "positive_scale": 0.1, "max_turn": math.inf}
    turn = {"last_base_pitch_unwrapped": [-1.0]}  # a quarter turn and a bit back from upright
    assert rate(one_env(base_ang_vel=[0, -3.0, 0], **turn), **kw).item() == pytest.approx(3.0)
    assert rate(one_env(base_ang_vel=[0, -9.0, 0], **turn), **kw).item() == pytest.approx(7.0)
    assert rate(one_env(base_ang_vel=[0, 2.0, 0], **turn), **kw).item() == pytest.approx(-0.2)
    assert rate(one_env(base_ang_vel=[0, 8.0, 0], **turn), **kw).item() == pytest.approx(-0.5)
    one_turn = {**kw, "max_turn": 2 * math.pi}  # the backflip task's: nothing past a full turn
    assert rate(one_env(base_ang_vel=[0, -3.0, 0], **turn), **one_turn).item() == pytest.approx(3.0)
    assert rate(one_env(base_ang_vel=[0, -3.0, 0], last_base_pitch_unwrapped=[-6.3]), **one_turn).item() == 0.0

    progress = REWARD_TERMS.get("pitch_progress").fn
    # across the +-pi seam: 3.1 -> -3.1 is a +0.083 rad step, not -6.2
    seam = one_env(base_rpy=[0, -3.1, 0], last_base_rpy=[0, 3.1, 0])
    assert progress(seam).item() == pytest.approx(2 * math.pi - 6.2, abs=1e-5)
    assert progress(one_env(base_rpy=[0, 0.1, 0], last_base_rpy=[0, 0.3, 0])).item() == 0.0

    rot = REWARD_TERMS.get("gravity_rotation").fn
    kw = {"positive_scale": 20.0, "negative_scale": 2.0, "max_turn": math.inf}
    # upright half (g_z < 0): nose-up rotation lowers g_x -> rewarded
    up = one_env(projected_gravity=[-0.2, 0, -0.98], last_projected_gravity=[-0.1, 0, -0.99], **turn)
    assert rot(up, **kw).item() == pytest.approx(20.0 * 0.1, rel=1e-5)
    # upside-down half (g_z > 0): continuing the flip raises g_x -> rewarded
    over = one_env(projected_gravity=[-0.8, 0, 0.6], last_projected_gravity=[-0.9, 0, 0.44], **turn)
    assert rot(over, **kw).item() == pytest.approx(20.0 * 0.1, rel=1e-5)
    # the wrong way in the upright half -> penalised at the small scale
    back = one_env(projected_gravity=[0.1, 0, -0.99], last_projected_gravity=[-0.1, 0, -0.99], **turn)
    assert rot(back, **kw).item() == pytest.approx(-2.0 * 0.2, rel=1e-5)
    # the same rotation in a second turn earns nothing under a one-turn limit
    second = one_env(projected_gravity=[-0.2, 0, -0.98], last_projected_gravity=[-0.1, 0, -0.99],
                     last_base_pitch_unwrapped=[-6.5])
    assert rot(second, **{**kw, "max_turn": 2 * math.pi}).item() == 0.0


@pytest.mark.unit
def test_importing_rewards_does_not_import_torch():
    code = ("import sys, lapp_cli.rewards, lapp_cli.rewards.compose, lapp_cli.metrics, lapp_cli.state, "
            "lapp_cli.observations; assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


RATE = 7.0  # rad/s, a brisk backflip
FULL_TURN_STEPS = 45  # 45 steps of 0.14 rad: 361 deg
HIGH = 2.0  # m: the base far above the ground, no contact
HEADING = math.pi / 2
TILT = 0.3  # rad: roll of the lateral axis kept through the tilted flip

# The backflip task's terms: the spin terms pay in every quarter of a clean flip, the attitude penalties
# cost nothing there; the rest (height, take-off speed, torques, contact) do not see the rotation.
SPIN = ("pitch_rate", "flip_progress", "gravity_rotation")
ATTITUDE = ("ang_vel_x", "ang_vel_z", "flip_roll_sq", "flip_yaw_sq", "gravity_y")
ROTATION_BLIND = ("lin_vel_z_world_sq", "torques", "dof_acc", "base_ground_contact", "height_max")
LANDING = ("flip_landed",)  # pays standing after the turn: 0 in the air
OVERTURN = ("flip_overturn",)  # charges the turn past one flip
# what tasks/backflip.toml had before: Euler roll and yaw, world-frame rates, the Euler pitch's progress
EULER_REWARD = {"roll_rate_sq": -0.05, "yaw_rate_sq": -0.2, "roll_sq": -0.2, "yaw_sq": -1.0, "pitch_rate": 1.0,
                "pitch_progress": 20.0, "gravity_rotation": 1.0}


def quat(axis: tuple[float, float, float], angle: np.ndarray) -> np.ndarray:
    """(n, 4) w x y z turns by ``angle`` about a unit ``axis``."""
    half = 0.5 * np.asarray(angle, dtype=np.float64)
    return np.column_stack([np.cos(half), *(np.sin(half) * a for a in axis)])


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quaternion products a * b, row by row: b's turn is about the body axes a leaves."""
    w1, v1, w2, v2 = a[:, :1], a[:, 1:], b[:, :1], b[:, 1:]
    return np.column_stack([w1 * w2 - (v1 * v2).sum(1, keepdims=True), w1 * v2 + w2 * v1 + np.cross(v1, v2)])


# env: (start orientation, body axis of the turn, signed rate about it); a backward flip is nose up,
# a negative turn about the body y axis (which points left)
MOTIONS = {
    "flip": (quat((0, 0, 1), [0.0]), (0, 1, 0), -RATE),
    "yawed_flip": (quat((0, 0, 1), [HEADING]), (0, 1, 0), -RATE),
    "sideways_roll": (quat((0, 0, 1), [0.0]), (1, 0, 0), RATE),
    "tilted_flip": (quat((1, 0, 0), [TILT]), (0, 1, 0), -RATE),
    "tumble": (quat((0, 0, 1), [0.0]), (0, 1, 0), -2 * RATE),  # two turns in the time of one
}


@pytest.fixture(scope="module")
def flips() -> tuple[dict[str, list[dict[str, np.ndarray]]], float]:
    """Per motion, the named state at the start and after each of FULL_TURN_STEPS policy steps."""
    spec = load_task(TASKS / "backflip.toml")
    sim = spec.sim.model_copy(update={"num_envs": len(MOTIONS)})
    backend = MujocoBackend(sim)
    n, dt, rows = backend.num_envs, backend.dt, np.arange(len(MOTIONS))
    qpos, qvel = backend.batch.bind("qpos"), backend.batch.bind("qvel")
    starts = np.concatenate([m[0] for m in MOTIONS.values()])
    axes = np.array([m[1] for m in MOTIONS.values()], dtype=np.float64)
    rates = np.array([m[2] for m in MOTIONS.values()])

    def place(k: int) -> None:
        """The base at step k of its turn, with the body rate of the turn (free joint: body angular)."""
        turn = np.concatenate([quat(tuple(a), [r * k * dt]) for a, r in zip(axes, rates, strict=True)])
        qpos[:, 0:3] = [0.0, 0.0, HIGH]
        qpos[:, 3:7] = compose(starts, turn)
        qpos[:, 7:] = backend.default_joint_pos
        qvel[:] = 0.0
        qvel[:, 3:6] = axes * rates[:, None]
        backend.batch.forward(rows)

    def snapshot() -> dict[str, np.ndarray]:
        return {k: v.numpy().copy() for k, v in backend.state.items()}

    place(0)  # a fresh episode at the start orientation, as reset() ends one
    backend._read(slice(None))
    backend._start_episodes(rows)
    history = [snapshot()]
    for k in range(1, FULL_TURN_STEPS + 1):  # step() with the scripted motion in place of the physics
        backend._begin_step(torch.zeros(n, backend.num_actions))
        place(k)
        backend._read(slice(None))
        backend._finish_step(np.zeros(n, dtype=bool))
        history.append(snapshot())
    per_motion = {name: [{k: v[i] for k, v in s.items()} for s in history] for i, name in enumerate(MOTIONS)}
    return per_motion, dt


def rewards(steps: list[dict[str, np.ndarray]], table: dict[str, RewardTermSpec], dt: float
            ) -> dict[str, np.ndarray]:
    """Each weighted term (steps,) of the reward ``table`` over the policy steps after the start."""
    composer = RewardComposer(table, dt)
    out: dict[str, list[float]] = {name: [] for name in composer.names}
    for s in steps[1:]:
        _, per_term = composer({k: torch.from_numpy(v[None]) for k, v in s.items()})
        for name, value in per_term.items():
            out[name].append(float(value[0]))
    return {name: np.array(v) for name, v in out.items()}


def backflip_table() -> dict[str, RewardTermSpec]:
    return dict(load_task(TASKS / "backflip.toml").reward)


def quarters(steps: int, dt: float) -> np.ndarray:
    """The quarter of the turn (0..3) each policy step after the start falls in, by its mid-step angle."""
    mid = (np.arange(1, steps + 1) - 0.5) * RATE * dt
    return np.minimum(mid // (math.pi / 2), 3).astype(int)


@pytest.mark.unit
def test_the_backflip_task_is_made_of_the_terms_sorted_here() -> None:
    assert set(backflip_table()) == set(SPIN + ATTITUDE + ROTATION_BLIND + LANDING + OVERTURN)


@pytest.mark.integration
def test_spin_terms_pay_and_attitude_terms_cost_nothing_in_every_quarter_of_a_clean_flip(flips) -> None:
    per_motion, dt = flips
    for motion in ("flip", "yawed_flip"):
        terms = rewards(per_motion[motion], backflip_table(), dt)
        quarter = quarters(FULL_TURN_STEPS, dt)
        for q in range(4):
            for name in SPIN:
                assert terms[name][quarter == q].sum() > 0.5, (motion, name, q)
        for name in ("pitch_rate", "flip_progress"):  # these two pay on every single step
            assert terms[name].min() > 0.9, (motion, name)
        # every step pays its turn, the last only up to the full turn (45 steps turn 361 deg)
        np.testing.assert_allclose(terms["flip_progress"][:-1], 20.0 * RATE * dt, rtol=1e-4)
        assert terms["flip_progress"].sum() == pytest.approx(20.0 * 2 * math.pi, rel=1e-4)
        assert np.abs(terms["flip_landed"]).max() == 0.0  # in the air
        # only the last step's degree past the full turn costs (45 steps turn 361 deg)
        assert np.all(terms["flip_overturn"][:-1] == 0.0)
        assert terms["flip_overturn"][-1] == pytest.approx(-20.0 * math.radians(1.0), rel=0.05)
        for name in ATTITUDE:
            if motion == "yawed_flip" and name == "flip_yaw_sq":
                continue  # the heading itself costs, and the same before and through the flip (below)
            assert np.abs(terms[name]).max() < 1e-6, (motion, name)


@pytest.mark.integration
def test_a_yawed_flip_keeps_the_lateral_axis_tilt_and_heading_it_started_with(flips) -> None:
    per_motion, dt = flips
    steps = per_motion["yawed_flip"]
    attitude = np.array([s["base_flip_rpy"] for s in steps])
    np.testing.assert_allclose(attitude[:, 0], 0.0, atol=1e-6)
    np.testing.assert_allclose(attitude[:, 2], HEADING, atol=1e-6)
    yaw_cost = rewards(steps, backflip_table(), dt)["flip_yaw_sq"]
    np.testing.assert_allclose(yaw_cost, -1.0 * HEADING**2, rtol=1e-5)  # the start heading's cost, unchanged
    rates = np.array([s["base_ang_vel"] for s in steps])
    np.testing.assert_allclose(rates[:, [0, 2]], 0.0, atol=1e-6)  # what ang_vel_x and ang_vel_z read


@pytest.mark.integration
def test_the_flip_pitch_runs_the_whole_circle_and_the_unwrapped_pitch_counts_the_turn(flips) -> None:
    per_motion, dt = flips
    turned = -RATE * dt * np.arange(FULL_TURN_STEPS + 1)
    for motion in ("flip", "yawed_flip", "tilted_flip"):
        steps = per_motion[motion]
        pitch = np.array([s["base_flip_rpy"][1] for s in steps])
        np.testing.assert_allclose(np.unwrap(pitch), turned, atol=1e-5, err_msg=motion)
        unwrapped = np.array([s["base_pitch_unwrapped"][0] for s in steps])
        # tilted: the shortest turn of gravity along a cone falls short by ~1e-4 of each 0.14 rad step
        tolerance = {"atol": 2e-3} if motion == "tilted_flip" else {"atol": 1e-4}
        np.testing.assert_allclose(unwrapped, turned, err_msg=motion, **tolerance)


@pytest.mark.integration
def test_backflip_rotation_is_a_full_turn_for_flips_and_zero_for_a_sideways_roll(flips) -> None:
    per_motion, dt = flips
    full = math.degrees(RATE * dt * FULL_TURN_STEPS)
    assert full == pytest.approx(361.0, abs=0.1)

    def rotation(motion: str) -> float:
        steps = per_motion[motion]
        return episode_metric("backflip_rotation", {k: np.stack([s[k] for s in steps]) for k in steps[0]}, dt)

    for motion in ("flip", "yawed_flip", "tilted_flip"):
        assert rotation(motion) == pytest.approx(full, abs=0.2), motion
    assert rotation("sideways_roll") == pytest.approx(0.0, abs=1e-3)
    roll = np.array([s["base_pitch_unwrapped"][0] for s in per_motion["sideways_roll"]])
    np.testing.assert_allclose(roll, 0.0, atol=1e-5)  # not a pi jump each time the lateral axis stands up


@pytest.mark.integration
def test_a_sideways_roll_earns_no_spin_reward(flips) -> None:
    per_motion, dt = flips
    terms = rewards(per_motion["sideways_roll"], backflip_table(), dt)
    for name in SPIN:
        assert np.abs(terms[name]).sum() < 1e-3, name
    assert terms["ang_vel_x"].sum() == pytest.approx(-0.05 * RATE**2 * FULL_TURN_STEPS, rel=1e-5)
    assert terms["flip_roll_sq"].sum() < -5.0  # the lateral axis tilts all the way round


@pytest.mark.integration
def test_the_euler_terms_the_task_used_before_fight_the_same_flip(flips) -> None:
    """The harness sees the fault it guards against: Euler roll and yaw at +-pi upside down."""
    per_motion, dt = flips
    euler = np.array([s["base_rpy"] for s in per_motion["flip"]])
    assert np.abs(euler[:, 0]).max() > 3.0 and np.abs(euler[:, 2]).max() > 3.0
    flip = np.array([s["base_flip_rpy"] for s in per_motion["flip"]])
    np.testing.assert_allclose(flip[:, [0, 2]], 0.0, atol=1e-6)
    old = rewards(per_motion["flip"], {k: RewardTermSpec(weight=w) for k, w in EULER_REWARD.items()}, dt)
    quarter = quarters(FULL_TURN_STEPS, dt)
    assert old["roll_sq"].sum() + old["yaw_sq"].sum() < -200.0
    assert old["pitch_progress"][quarter == 0].sum() == 0.0 and old["pitch_progress"][quarter == 3].sum() == 0.0
    yawed = rewards(per_motion["yawed_flip"], {"roll_rate_sq": RewardTermSpec(weight=-0.05)}, dt)
    np.testing.assert_allclose(yawed["roll_rate_sq"], -0.05 * RATE**2, rtol=1e-5)  # the flip is a world x turn


def episode(steps: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([s[k] for s in steps]) for k in steps[0]}


@pytest.mark.integration
def test_turning_on_past_one_full_turn_earns_nothing_more(flips) -> None:
    per_motion, dt = flips
    terms = rewards(per_motion["tumble"], backflip_table(), dt)
    progress = terms["flip_progress"]
    assert progress.sum() == pytest.approx(20.0 * 2 * math.pi, rel=1e-4)  # one turn's pay for two turns
    assert np.all(progress[FULL_TURN_STEPS // 2 + 1:] == 0.0)
    # every spin term, not only flip_progress: nothing once the turn from upright is complete ...
    turned = np.array([s["last_base_pitch_unwrapped"][0] for s in per_motion["tumble"][1:]]) <= -2 * math.pi
    assert 0 < turned.sum() < FULL_TURN_STEPS - 10
    for name in SPIN:
        assert np.all(terms[name][turned] == 0.0), name
    # ... so two turns pay no more than one clean flip does
    clean = rewards(per_motion["flip"], backflip_table(), dt)
    assert sum(terms[n].sum() for n in SPIN) <= sum(clean[n].sum() for n in SPIN) + 1e-6
    tumble = episode(per_motion["tumble"])
    assert episode_metric("backflip_rotation", tumble, dt) == pytest.approx(2 * 361.0, abs=0.5)
    assert episode_metric("backflip_rotation", tumble, dt, {"max_deg": 360.0}) == pytest.approx(360.0, abs=1e-6)
    # the teacher's criterion is the capped one: a tumble is not scored as a better flip
    criteria = {c.name: c for c in load_task(TASKS / "backflip.toml").teacher.criteria}
    assert criteria["backflip_rotation"].params == {"max_deg": 360.0}


@pytest.mark.integration
def test_standing_on_the_feet_after_the_turn_is_a_landing_and_before_it_is_not(flips) -> None:
    per_motion, dt = flips
    table = {"flip_landed": backflip_table()["flip_landed"]}
    steps = [{**s, "feet_contacts": np.ones_like(s["feet_contacts"])} for s in per_motion["flip"]]
    landed = rewards(steps, table, dt)["flip_landed"]
    turned = np.degrees(RATE * dt * np.arange(1, FULL_TURN_STEPS + 1))
    np.testing.assert_array_equal(landed, (turned >= 330.0).astype(float))  # upright again and turned
    lifted = [{**s, "feet_contacts": np.zeros_like(s["feet_contacts"])} for s in steps]
    assert rewards(lifted, table, dt)["flip_landed"].sum() == 0.0  # upright after the turn, but in the air
    share = episode_metric("flip_landed", episode(steps), dt)
    assert share == pytest.approx(float((turned >= 330.0).sum()) / (FULL_TURN_STEPS + 1), abs=1e-9)


@pytest.mark.integration
def test_spinning_on_past_one_full_turn_costs_what_the_turn_paid(flips) -> None:
    per_motion, dt = flips
    table = backflip_table()
    tumble, clean = rewards(per_motion["tumble"], table, dt), rewards(per_motion["flip"], table, dt)
    second_turn = 2 * RATE * dt * FULL_TURN_STEPS - 2 * math.pi  # rad turned past the first full turn
    assert tumble["flip_overturn"].sum() == pytest.approx(-20.0 * second_turn, rel=1e-4)
    unwrapped = np.array([s["base_pitch_unwrapped"][0] for s in per_motion["tumble"]])
    before = unwrapped[1:] > -2 * math.pi  # steps that end short of the full turn cost nothing
    assert np.all(tumble["flip_overturn"][before] == 0.0)
    # a tumble nets less than one clean flip: the second turn takes back about what flip_progress paid
    spin = SPIN + OVERTURN
    assert sum(tumble[n].sum() for n in spin) < sum(clean[n].sum() for n in spin) - 100.0
    # the teacher's view: degrees past the turn, ~0 for the clean flip, the whole second turn for the tumble
    assert episode_metric("flip_overturn", episode(per_motion["flip"]), dt) == pytest.approx(1.0, abs=0.2)
    assert episode_metric("flip_overturn", episode(per_motion["tumble"]), dt) == pytest.approx(
        math.degrees(second_turn), abs=0.5)
    late = {k: v[FULL_TURN_STEPS // 2 + 5:] for k, v in episode(per_motion["tumble"]).items()}
    assert episode_metric("flip_overturn", late, dt) == pytest.approx(
        math.degrees(unwrapped[FULL_TURN_STEPS // 2 + 5] - unwrapped[-1]), abs=0.5)  # a segment inside turn 2
    criteria = {c.name: c for c in load_task(TASKS / "backflip.toml").teacher.criteria}
    assert criteria["flip_overturn"].weight == -criteria["backflip_rotation"].weight
