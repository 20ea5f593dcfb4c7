"""Eval metrics on constructed episodes with answers known by construction: metric names and what a task can
compute, the summary over episodes, success rules (the manipulation tasks' on their real scenes), empty
episodes.  The registry metrics themselves are tests/metrics/test_library.py's."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from lapp_cli.env import TaskEnv
from lapp_cli.evaluation import metrics as em
from lapp_cli.evaluation.metrics import EmptyEpisodeWarning, Episodes, success_rule, summarize
from lapp_cli.metrics import METRICS
from lapp_cli.spec import SpecError
from lapp_cli.validate import load_task
from tests.conftest import ROOT, TASKS

DT = 0.02


def episode(steps: int, contacts: list[list[int]] | None = None, vx: float = 1.0, command: float = 1.5,
            pitch: np.ndarray | None = None, slip: float = 0.0, base_contact: float = 0.0) -> dict[str, np.ndarray]:
    """A constructed episode: contacts repeat their pattern; pitch (rad) sets projected gravity and the
    unwrapped pitch (a turn about the lateral axis alone)."""
    pattern = np.asarray(contacts if contacts is not None else [[1, 1, 1, 1]], dtype=np.float32)
    c = np.resize(pattern, (steps, 4))
    p = np.zeros(steps) if pitch is None else np.asarray(pitch)
    gravity = np.stack([np.sin(p), np.zeros(steps), -np.cos(p)], axis=-1)
    return {
        "feet_contacts": c,
        "feet_slip_speed": np.where(c > 0, slip, 0.7).astype(np.float32),  # air speed must never count
        "base_lin_vel": np.tile([vx, 0.0, 0.0], (steps, 1)),
        "command": np.tile([command, 0.0, 0.0], (steps, 1)),
        "projected_gravity": gravity,
        "base_pitch_unwrapped": p[:, None],
        "base_contact": np.full((steps, 1), base_contact),
    }


BOUND = [[1, 1, 0, 0]] * 3 + [[0, 0, 1, 1]] * 3
TROT_NO_OVERLAP = [[1, 0, 0, 1]] * 3 + [[0, 1, 1, 0]] * 3


# --- names and what a task can compute ------------------------------------------------------------


@pytest.mark.unit
def test_all_expands_to_what_the_task_can_compute(plane, backflip) -> None:
    assert em.resolve("all", plane) == ["sync_error", "cadence", "backflip_rotation", "velocity_tracking", "gait",
                                        "fall_rate"]
    flip = em.resolve("all", backflip)
    assert "success_rate" in flip and "velocity_tracking" not in flip  # no velocity command when flipping
    assert em.resolve("gait, sync_error,gait", plane) == ["gait", "sync_error"]
    assert em.resolve(["cadence", "fall_rate"], plane) == ["cadence", "fall_rate"]


@pytest.mark.unit
def test_unknown_or_uncomputable_metric_is_a_spec_error(plane, backflip) -> None:
    with pytest.raises(SpecError, match=r"unknown metric 'sync_eror' \(did you mean 'sync_error'\?\)"):
        em.resolve("sync_eror", plane)
    with pytest.raises(SpecError, match="success_rate is not defined for task 'plane'.*backflip"):
        em.resolve("success_rate", plane)
    with pytest.raises(SpecError, match="no velocity command"):
        em.resolve("velocity_tracking", backflip)
    with pytest.raises(SpecError, match="at least one metric"):
        em.resolve(" , ", plane)


@pytest.mark.unit
def test_every_row_and_condition_names_a_registry_metric_with_valid_params() -> None:
    for rows in em.GROUPS.values():
        for row in rows:
            METRICS.get(row.metric).resolve_params(dict(row.params))
    rules = [rule for path in sorted(TASKS.glob("*.toml")) if (rule := em.success_rule(load_task(path)))]
    assert rules, "some shipped task defines [eval.success]"
    for rule in rules:
        for cond in rule.conditions:
            METRICS.get(cond.metric).resolve_params(dict(cond.params))
    labels = [row.label for rows in em.GROUPS.values() for row in rows]
    assert len(labels) == len(set(labels))


@pytest.mark.unit
def test_required_state_covers_rows_and_success_conditions(plane, backflip) -> None:
    assert {"feet_contacts", "feet_slip_speed"} <= set(em.required_state(["gait"], plane))
    assert {"base_lin_vel", "command"} <= set(em.required_state(["velocity_tracking"], plane))
    assert "base_contact" in em.required_state(["success_rate"], backflip)
    assert "base_contact" not in em.required_state(["success_rate"], plane)  # no rule there


# --- the summary over episodes --------------------------------------------------------------------


@pytest.mark.unit
def test_summary_of_known_gaits_and_velocities(plane) -> None:
    eps = em.Episodes([episode(60, BOUND, vx=1.2), episode(60, TROT_NO_OVERLAP, vx=1.6)],
                      np.array([False, False]), DT)
    out = em.summarize(["sync_error", "velocity_tracking", "cadence"], eps, plane)
    # a perfect bound scores 0, a trot without overlap 2 (both pairs disagree on every step)
    assert out["sync_error"]["values"] == [0.0, 2.0]
    assert out["sync_error"]["mean"] == 1.0 and out["sync_error"]["std"] == 1.0
    assert out["sync_error"]["min"] == 0.0 and out["sync_error"]["max"] == 2.0 and out["sync_error"]["n"] == 2
    np.testing.assert_allclose(out["velocity_error"]["values"], [0.3, 0.1], atol=1e-9)
    np.testing.assert_allclose(out["forward_velocity"]["mean"], 1.4)
    # 60 steps (1.2 s) of a 6-step cycle: a foot that starts down touches down 9 times, one that starts in
    # the air 10 times; two of each in both gaits
    np.testing.assert_allclose(out["cadence"]["values"], [9.5 / 1.2, 9.5 / 1.2])
    assert out["velocity_error"]["group"] == "velocity_tracking" and out["velocity_error"]["unit"] == "m/s"


@pytest.mark.unit
def test_gait_rows_per_foot(plane) -> None:
    # FL down 2 of every 4 steps; FR always down; RL never; RR alternates step by step.  Slip 0.05 m/s down.
    pattern = [[1, 1, 0, 1], [1, 1, 0, 0], [0, 1, 0, 1], [0, 1, 0, 0]]
    eps = em.Episodes([episode(100, pattern, slip=0.05)], np.array([False]), DT)
    out = em.summarize(["gait"], eps, plane)
    assert [out[f"contact_fraction_{f}"]["mean"] for f in ("FL", "FR", "RL", "RR")] == [0.5, 1.0, 0.0, 0.5]
    # touch-downs in 2 s: FL 24 (one per cycle after the first), FR 0, RL 0; RR's one-step lifts are contact
    # flicker, not flights, as the backends' two-step filter counts them (49 raw 0 -> 1 transitions)
    np.testing.assert_allclose([out[f"touchdown_rate_{f}"]["mean"] for f in ("FL", "FR", "RL", "RR")],
                               [24 / 2.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose([out[f"foot_slip_{f}"]["mean"] for f in ("FL", "FR", "RR")], 0.05, rtol=1e-6)
    assert out["foot_slip_RL"]["mean"] == 0.0  # never in contact: nothing to slip
    np.testing.assert_allclose(out["foot_slip"]["mean"], 0.05, rtol=1e-6)


@pytest.mark.unit
def test_fall_rate_and_episodes_of_different_lengths(plane) -> None:
    eps = em.Episodes([episode(n) for n in (10, 50, 50, 50)], np.array([True, False, False, False]), DT)
    out = em.summarize(["fall_rate", "backflip_rotation"], eps, plane)
    assert out["fall_rate"]["mean"] == 0.25 and out["fall_rate"]["values"] == [1.0, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(out["episode_length"]["values"], [0.2, 1.0, 1.0, 1.0])
    assert out["backflip_rotation"]["max"] == 0.0


def flip(turns: float, steps: int = 150, settle: int = 50) -> np.ndarray:
    """Pitch (rad) rotating backwards (nose up = negative) by ``turns`` then holding still."""
    return np.concatenate([np.linspace(0.0, -2 * math.pi * turns, steps), np.full(settle, -2 * math.pi * turns)])


@pytest.mark.unit
def test_backflip_success_rule(backflip) -> None:
    n = 200
    eps = em.Episodes([
        episode(n, pitch=flip(1.0)),  # a full turn, landed upright: success
        episode(n, pitch=flip(0.5)),  # half a turn, lands on its back
        episode(n, pitch=flip(1.0)),  # a full turn, but the episode ended in a termination
        episode(n, pitch=flip(1.0), base_contact=1.0),  # a full turn with the body on the ground
        episode(n, pitch=flip(1.25)),  # 450 deg: rotated past upright, ends 90 deg off
    ], np.array([False, False, True, False, False]), DT)
    out = em.summarize(["success_rate", "backflip_rotation"], eps, backflip)
    assert out["success_rate"]["values"] == [1.0, 0.0, 0.0, 0.0, 0.0]
    assert out["success_rate"]["mean"] == pytest.approx(0.2)
    np.testing.assert_allclose(out["backflip_rotation"]["values"], [360, 180, 360, 360, 450], atol=1e-6)
    assert em.success_rule(backflip) == em.success_rule(load_task(TASKS / "backflip.toml"))  # from the task file


REPO = ROOT


def env_of(task: str, *sets: str) -> TaskEnv:
    return TaskEnv(load_task(REPO / "tasks" / f"{task}.toml", ["sim.num_envs=4", *sets]), obs_noise=False)


def episode_with(env: TaskEnv, place: dict[str, tuple[list[float], list[float]]], steps: int = 15) -> dict:
    """Put free objects at (position, quaternion), zero their velocity, step with zero action and record the
    episode the success rule reads."""
    backend = env.backend
    for name, (pos, quat) in place.items():
        adr = int(backend.model.jnt_qposadr[backend.model.joint(f"{name}:free").id])
        backend._qpos[:, adr:adr + 3] = pos
        backend._qpos[:, adr + 3:adr + 7] = quat
        backend._qvel[:] = 0.0
    rows: dict[str, list[np.ndarray]] = {}
    zero = torch.zeros(env.num_envs, env.num_actions)
    for _ in range(steps):
        env.step(zero)
        for key, value in env.state.items():
            rows.setdefault(key, []).append(value[0].numpy().copy())
    return {k: np.stack(v) for k, v in rows.items()}


def yaw(angle: float) -> list[float]:
    return [math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)]


@pytest.mark.integration
@pytest.mark.parametrize(("task", "reached", "missed"), [
    ("hand_over", {"object": ([0.0, -0.64, 0.58], yaw(0.0))}, {"object": ([0.0, -0.39, 0.56], yaw(0.0))}),
    ("swing_cup", {"object": ([0.0, -0.465, 0.452], yaw(-math.pi / 2))},
     {"object": ([0.0, -0.465, 0.452], yaw(0.0))}),  # a quarter turn is not the goal
    ("kettle", {"object": ([0.0, -0.45, 0.462], yaw(math.pi / 2))},  # 13 cm on: the spout over the bucket
     {"object": ([0.0, -0.58, 0.462], yaw(math.pi / 2))}),
])
def test_success_rules_tell_a_reached_goal_from_a_missed_one(task: str, reached: dict, missed: dict) -> None:
    env = env_of(task)
    try:
        rule = success_rule(env.spec)
        assert rule is not None
        assert rule.succeeded(episode_with(env, reached), env.dt, terminated=False)
        env.reset_all()
        assert not rule.succeeded(episode_with(env, missed), env.dt, terminated=False)
    finally:
        env.close()


# --- 7. a metric over an empty episode ------------------------------------------------------------


@pytest.mark.unit
def test_metrics_over_empty_or_nan_episodes_are_nan_with_a_warning() -> None:
    from lapp_cli.evaluation.metrics import required_state
    from lapp_cli.state import schema_for

    GO2_STATE = schema_for("go2")

    spec = load_task(TASKS / "plane.toml")
    names = ["sync_error", "backflip_rotation", "gait", "fall_rate"]
    wanted = required_state(names, spec)
    good = {n: np.zeros((20, *GO2_STATE.describe(n).shape), np.float32) for n in wanted}
    empty = {n: np.zeros((0, *GO2_STATE.describe(n).shape), np.float32) for n in wanted}
    nan = {n: np.full((20, *GO2_STATE.describe(n).shape), np.nan, np.float32) for n in wanted}
    episodes = Episodes([good, empty, nan], np.array([False, True, False]), 0.02)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = summarize(names, episodes, spec)
    assert any(issubclass(w.category, EmptyEpisodeWarning) for w in caught)
    rotation = out["backflip_rotation"]
    assert math.isnan(rotation["values"][1]) and rotation["n"] >= 1 and math.isfinite(rotation["mean"])
    assert out["episode_length"]["values"][1] == 0.0
    with pytest.warns(EmptyEpisodeWarning, match="no steps"):
        only_empty = summarize(["backflip_rotation"], Episodes([empty], np.array([False]), 0.02), spec)
    assert math.isnan(only_empty["backflip_rotation"]["mean"]) and only_empty["backflip_rotation"]["n"] == 0
