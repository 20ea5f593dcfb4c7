"""A flip the rewards can see: scripted turns of the Go2's free joint in MuJoCo, read through the backend's
own fill and bookkeeping, against the backflip task's reward terms and the ``backflip_rotation`` metric.

Each env turns the base about one body axis at a constant rate from a fixed start orientation, sampled at
the policy dt: the state is what ``MujocoBackend`` fills from the written ``qpos``/``qvel`` (no physics
step, so the motion is exactly the scripted one).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from lapp_backends.mujoco import MujocoBackend

from lapp_cli.metrics.library import episode_metric
from lapp_cli.rewards.compose import RewardComposer
from lapp_cli.spec.models import RewardTermSpec
from lapp_cli.validate import load_task

from .conftest import TASKS

torch.set_num_threads(1)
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


def test_the_backflip_task_is_made_of_the_terms_sorted_here() -> None:
    assert set(backflip_table()) == set(SPIN + ATTITUDE + ROTATION_BLIND + LANDING + OVERTURN)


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


def test_a_sideways_roll_earns_no_spin_reward(flips) -> None:
    per_motion, dt = flips
    terms = rewards(per_motion["sideways_roll"], backflip_table(), dt)
    for name in SPIN:
        assert np.abs(terms[name]).sum() < 1e-3, name
    assert terms["ang_vel_x"].sum() == pytest.approx(-0.05 * RATE**2 * FULL_TURN_STEPS, rel=1e-5)
    assert terms["flip_roll_sq"].sum() < -5.0  # the lateral axis tilts all the way round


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
