"""Segment metrics on constructed sequences with answers known by construction, and touch-downs counted as
the backend counts them on a real MuJoCo rollout."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lapp_cli.metrics import METRICS
from lapp_cli.metrics.library import compute, episode_metric, episode_metrics, unwrapped_pitch
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task
from tests.conftest import TASKS, built_in

GO2_STATE = schema_for("go2")  # the legged family's state schema, as the Go2 has it
HANDS_STATE = schema_for("shadow_hands")  # the bimanual family's, as the two Shadow Hands have it
STATE = {**HANDS_STATE, **GO2_STATE}

DT = 0.02


def batch(*sequences: list) -> np.ndarray:
    return np.stack([np.asarray(s, dtype=np.float32) for s in sequences])


def repeat(pattern: list[list[int]], times: int) -> list[list[int]]:
    return [row for _ in range(times) for row in pattern]


BOUND = repeat([[1, 1, 0, 0]] * 3 + [[0, 0, 1, 1]] * 3, 4)  # front pair, then rear pair
# trot with a double-support step between the diagonals: 4 of every 6 steps are fully unsynchronised
TROT = repeat([[1, 0, 0, 1]] * 2 + [[1, 1, 1, 1]] + [[0, 1, 1, 0]] * 2 + [[1, 1, 1, 1]], 4)
PRONK = repeat([[1, 1, 1, 1]] * 3 + [[0, 0, 0, 0]] * 3, 4)


def metric(name: str, dt: float = DT, **arrays_and_params) -> np.ndarray:
    seg = {k: v for k, v in arrays_and_params.items() if k in STATE}
    params = {k: v for k, v in arrays_and_params.items() if k not in STATE}
    return compute(name, seg, dt, params)


TESTED: set[str] = set()


def covers(*names: str):
    TESTED.update(names)
    return lambda fn: fn


@pytest.mark.unit
@covers("sync_error", "trot_sync_error", "pronk_sync_error")
def test_sync_errors_on_known_gaits():
    contacts = batch(BOUND, TROT, PRONK)
    np.testing.assert_allclose(metric("sync_error", feet_contacts=contacts), [0.0, 4 / 3, 0.0])
    np.testing.assert_allclose(metric("trot_sync_error", feet_contacts=contacts), [2.0, 0.0, 0.0])
    # bound and trot are 2-2 splits (2 feet must change) except the trot's all-down steps
    np.testing.assert_allclose(metric("pronk_sync_error", feet_contacts=contacts), [2.0, 4 / 3, 0.0])
    one_odd = batch([[1, 1, 1, 0]] * 5 + [[0, 0, 0, 0]] * 5)
    np.testing.assert_allclose(metric("pronk_sync_error", feet_contacts=one_odd), [0.5])


def counted_contacts(touchdowns: list[int], steps: int, start_down: list[bool]) -> np.ndarray:
    """(steps, 4) contacts with exactly ``touchdowns[i]`` 0 -> 1 transitions for foot i."""
    c = np.zeros((steps, 4), dtype=np.float32)
    for foot, (count, down) in enumerate(zip(touchdowns, start_down, strict=True)):
        c[:, foot] = 1.0 if down else 0.0
        for k in range(count):
            t = 5 + 10 * k
            c[t - 3:t, foot] = 0.0  # a 3-step flight ending at step t
            c[t:t + 4, foot] = 1.0
    return c


@pytest.mark.unit
@covers("cadence", "touchdown_rate", "contact_fraction")
def test_cadence_counts_touchdowns_per_foot_per_second():
    # 100 steps at 0.02 s = 2 s; touch-downs per foot 3, 2, 4, 1; a foot that starts down is not a touch-down
    c = counted_contacts([3, 2, 4, 1], 100, [True, False, True, False])
    assert ((c[1:] > 0) & (c[:-1] == 0)).sum(axis=0).tolist() == [3, 2, 4, 1]
    seg = batch(c)
    np.testing.assert_allclose(metric("cadence", feet_contacts=seg), [(3 + 2 + 4 + 1) / 4 / 2.0])
    cadence = metric("cadence", feet_contacts=seg)
    np.testing.assert_allclose(metric("touchdown_rate", feet_contacts=seg), cadence)
    np.testing.assert_allclose(metric("touchdown_rate", feet_contacts=seg, foot="RL"), [2.0])
    np.testing.assert_allclose(metric("cadence", dt=0.01, feet_contacts=seg), [2.5])
    fractions = [metric("contact_fraction", feet_contacts=seg, foot=f)[0] for f in ("FL", "FR", "RL", "RR")]
    np.testing.assert_allclose(fractions, c.mean(axis=0))
    np.testing.assert_allclose(metric("contact_fraction", feet_contacts=seg), [c.mean()])
    np.testing.assert_allclose(metric("contact_fraction", feet_contacts=batch(BOUND)), [0.5])


@pytest.mark.unit
@covers("foot_slip")
def test_foot_slip_only_counts_contact_steps():
    contacts = batch([[1, 1, 0, 0], [1, 0, 0, 0]])
    speeds = batch([[0.2, 0.4, 9.0, 9.0], [0.6, 9.0, 9.0, 9.0]])  # 9 m/s in the air must be ignored
    np.testing.assert_allclose(metric("foot_slip", feet_contacts=contacts, feet_slip_speed=speeds),
                               [(0.2 + 0.4 + 0.6) / 3])
    np.testing.assert_allclose(metric("foot_slip", feet_contacts=contacts, feet_slip_speed=speeds, foot="FL"),
                               [0.4])
    np.testing.assert_allclose(metric("foot_slip", feet_contacts=contacts, feet_slip_speed=speeds, foot="RR"),
                               [0.0])  # never in contact


@pytest.mark.unit
@covers("velocity_error", "on_command", "forward_velocity", "lateral_velocity_abs", "yaw_rate_abs")
def test_velocity_metrics():
    vel = batch([[1.0, 0.2, 0.0], [2.0, -0.4, 0.1]], [[1.5, 0.0, 0.0], [1.5, 0.0, 0.0]])
    cmd = batch([[1.5, 0.0, 0.0]] * 2, [[1.5, 0.0, 0.0]] * 2)
    ang = batch([[0.0, 0.0, 0.5], [0.0, 0.0, -1.5]], [[0.0, 0.0, 0.0]] * 2)
    np.testing.assert_allclose(metric("velocity_error", base_lin_vel=vel, command=cmd), [0.5, 0.0])
    # share of steps within 0.3 m/s of the command (errors 0.5, 0.5 and 0, 0)
    np.testing.assert_allclose(metric("on_command", base_lin_vel=vel, command=cmd), [0.0, 1.0])
    np.testing.assert_allclose(metric("on_command", base_lin_vel=vel, command=cmd, tolerance=0.6), [1.0, 1.0])
    np.testing.assert_allclose(metric("forward_velocity", base_lin_vel=vel), [1.5, 1.5])
    np.testing.assert_allclose(metric("lateral_velocity_abs", base_lin_vel=vel), [0.3, 0.0], rtol=1e-6)
    np.testing.assert_allclose(metric("yaw_rate_abs", base_ang_vel=ang), [1.0, 0.0])


@pytest.mark.unit
@covers("height_error", "attitude_error", "upright", "max_height", "jump_height")
def test_posture_metrics():
    h = batch([[0.30], [0.40], [0.34], [0.20]])
    np.testing.assert_allclose(metric("height_error", base_height=h), [(0.04 + 0.06 + 0 + 0.14) / 4],
                               atol=1e-7)
    np.testing.assert_allclose(metric("height_error", base_height=h, target=0.3),
                               [(0 + 0.1 + 0.04 + 0.1) / 4], atol=1e-7)
    np.testing.assert_allclose(metric("max_height", base_height=h), [0.4], rtol=1e-6)
    peak = batch([[0.0], [0.0], [0.30], [0.37], [0.37]])  # base_height_max: 0 until the landing
    np.testing.assert_allclose(metric("jump_height", base_height_max=peak), [0.37], rtol=1e-6)
    rpy = batch([[0.1, -0.2, 3.0], [-0.3, 0.0, -3.0]])  # yaw does not count
    np.testing.assert_allclose(metric("attitude_error", base_rpy=rpy), [0.3], rtol=1e-6)
    tilt = np.radians([0, 30, 40, 90, 180])  # pitch angles; gravity z = -cos
    g = batch(np.stack([np.sin(tilt), 0 * tilt, -np.cos(tilt)], axis=1))
    np.testing.assert_allclose(metric("upright", projected_gravity=g), [2 / 5])
    np.testing.assert_allclose(metric("upright", projected_gravity=g, threshold=0.7), [3 / 5])


def gravity_in_body(pitch: np.ndarray) -> np.ndarray:
    """Projected gravity R^T (0, 0, -1) for the rotation R = R_y(pitch) of the base."""
    out = []
    for p in pitch:
        ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
        out.append(ry.T @ np.array([0.0, 0.0, -1.0]))
    return np.array(out)


@pytest.mark.unit
@covers("backflip_rotation")
def test_backflip_rotation_is_the_largest_drop_of_the_unwrapped_pitch_below_its_start():
    # R_y with a negative angle lifts the nose: body x axis gets a positive world z component
    nose = np.array([[np.cos(-0.3), 0, np.sin(-0.3)], [0, 1, 0], [-np.sin(-0.3), 0, np.cos(-0.3)]])[:, 0]
    assert nose[2] > 0
    turns = -np.linspace(0.0, 2.5 * np.pi, 200)  # 1.25 backward turns, 0.04 rad per step
    half_back = np.concatenate([turns[:100], turns[99::-1]])  # out to 224 deg and back
    pitch = batch(*(p[:, None] for p in (turns, -turns, half_back, turns + 1.0)))
    got = metric("backflip_rotation", base_pitch_unwrapped=pitch)
    np.testing.assert_allclose(got, [450.0, 0.0, -np.degrees(turns[99]), 450.0], atol=1e-3)
    # capped at one turn back from upright (0): the start's +1 rad counts, the second turn does not
    capped = metric("backflip_rotation", base_pitch_unwrapped=pitch, max_deg=360.0)
    np.testing.assert_allclose(capped, [360.0, 0.0, -np.degrees(turns[99]), 360.0 + np.degrees(1.0)], atol=1e-3)
    # the plots' pitch from gravity: Euler pitch folds back at 90 deg; this one keeps counting (rolls and
    # flips through an upright lateral axis are tests/rewards/test_terms.py's, on the backend's fill)
    np.testing.assert_allclose(unwrapped_pitch(gravity_in_body(turns)), turns, atol=1e-6)


@pytest.mark.unit
@covers("flip_overturn")
def test_overturn_is_the_turn_past_one_flip_from_upright_and_nothing_before_it():
    turns = -np.linspace(0.0, 2.5 * np.pi, 200)  # 1.25 backward turns from upright
    whole, first_part, second_part = turns[::2], turns[:100], turns[100:]  # to 450, to 224, from 226 deg
    pitch = batch(*(p[:, None] for p in (whole, first_part, second_part, -whole)))
    got = metric("flip_overturn", base_pitch_unwrapped=pitch)
    past = np.degrees(-whole[-1]) - 360.0  # ~90 deg into the second turn
    np.testing.assert_allclose(got, [past, 0.0, 90.0, 0.0], atol=1e-3)
    half = metric("flip_overturn", base_pitch_unwrapped=pitch, turn_deg=180.0)
    expected = [past + 180.0, np.degrees(-turns[99]) - 180.0, np.degrees(turns[100] - turns[-1]), 0.0]
    np.testing.assert_allclose(half, expected, atol=1e-3)  # the third starts past 180 deg: all its turn counts


@pytest.mark.unit
@covers("flip_landed")
def test_a_landing_is_standing_upright_on_three_feet_after_a_full_backward_turn():
    up, down = [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]
    turned, early = -np.radians(340.0), -np.radians(300.0)
    pitch = batch([[turned]] * 4, [[early]] * 4, [[turned]] * 4, [[turned]] * 4)
    gravity = batch([up] * 4, [up] * 4, [down] * 4, [up] * 4)
    feet = batch([[1, 1, 1, 0]] * 4, [[1, 1, 1, 1]] * 4, [[1, 1, 1, 1]] * 4, [[1, 1, 0, 0]] * 2 + [[1, 1, 1, 1]] * 2)
    got = metric("flip_landed", base_pitch_unwrapped=pitch, projected_gravity=gravity, feet_contacts=feet)
    np.testing.assert_allclose(got, [1.0, 0.0, 0.0, 0.5])  # landed; not turned far; on its back; half on 2 feet


@pytest.mark.unit
@covers("base_contact_rate", "collision_rate")
def test_body_contact_rates():
    base = batch([[0], [1], [1], [0]])
    coll = batch([[0], [2], [0], [1]])
    np.testing.assert_allclose(metric("base_contact_rate", base_contact=base), [0.5])
    np.testing.assert_allclose(metric("collision_rate", collisions=coll), [0.5])


def column(*values: float) -> list[list[float]]:
    """One segment's scalar entry over its steps, (T, 1)."""
    return [[v] for v in values]


def yaw_quat(angle: float) -> list[float]:
    return [float(np.cos(angle / 2)), 0.0, 0.0, float(np.sin(angle / 2))]


@pytest.mark.unit
@covers("object_goal_distance", "object_at_goal", "spout_container_distance", "spout_over_container")
def test_distance_metrics_reduce_over_the_steps():
    d = batch(column(0.3, 0.04, 0.2, 0.02), column(0.1, 0.1, 0.1, 0.1))
    np.testing.assert_allclose(metric("object_goal_distance", object_goal_distance=d), [0.14, 0.1])
    np.testing.assert_allclose(metric("object_goal_distance", object_goal_distance=d, reduce="last"), [0.02, 0.1])
    np.testing.assert_allclose(metric("object_goal_distance", object_goal_distance=d, reduce="min"), [0.02, 0.1])
    np.testing.assert_allclose(metric("object_at_goal", object_goal_distance=d), [0.5, 0.0])
    np.testing.assert_allclose(metric("spout_container_distance", spout_to_container=d, reduce="last"), [0.02, 0.1])
    np.testing.assert_allclose(metric("spout_over_container", spout_to_container=d, threshold=0.15), [0.5, 1.0])
    with pytest.raises(ValueError, match="reduce must be one of"):
        metric("object_goal_distance", object_goal_distance=d, reduce="median")


@pytest.mark.unit
@covers("cup_rotation_error", "cup_at_goal")
def test_cup_metrics_measure_the_turn_left_to_the_goal_yaw():
    quats = batch([yaw_quat(np.pi / 2), yaw_quat(0.0), yaw_quat(-np.pi / 2 + 0.1)])  # 180, 90, ~6 deg off
    err = metric("cup_rotation_error", object_quat=quats, goal_yaw=-np.pi / 2, reduce="last")
    np.testing.assert_allclose(err, [0.1], atol=1e-4)
    full = metric("cup_rotation_error", object_quat=quats, goal_yaw=-np.pi / 2)
    np.testing.assert_allclose(full, [(np.pi + np.pi / 2 + 0.1) / 3], atol=1e-4)
    np.testing.assert_allclose(metric("cup_at_goal", object_quat=quats, goal_yaw=-np.pi / 2), [1 / 3])
    # q and -q are the same orientation
    flipped = batch([[-x for x in yaw_quat(-np.pi / 2)]])
    np.testing.assert_allclose(metric("cup_rotation_error", object_quat=flipped, goal_yaw=-np.pi / 2), [0.0],
                               atol=1e-3)


@pytest.mark.unit
@covers("fingertips_near_object", "handle_distance", "object_speed", "forefinger_to_handle",
        "forefinger_to_container")
def test_hand_metrics_on_known_distances():
    far, near = [0.1] * 5, [0.1, 0.02, 0.1, 0.1, 0.1]
    right, left = batch([far, near, far, far]), batch([far, far, near, far])
    np.testing.assert_allclose(metric("fingertips_near_object", right_tips_to_object=right,
                                      left_tips_to_object=left), [0.5])
    handles = batch(column(0.1, 0.3)), batch(column(0.3, 0.1))
    np.testing.assert_allclose(metric("handle_distance", left_palm_to_left_handle=handles[0],
                                      right_palm_to_right_handle=handles[1]), [0.2])
    np.testing.assert_allclose(metric("object_speed", object_lin_vel=batch([[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]])), [3.0])
    np.testing.assert_allclose(metric("forefinger_to_handle", left_forefinger_to_handle=handles[0]), [0.2])
    np.testing.assert_allclose(metric("forefinger_to_container", right_forefinger_to_container=handles[1]), [0.2])


@pytest.mark.unit
def test_every_metric_is_tested_and_documented():
    assert set(built_in(METRICS)) == TESTED
    for name, entry in built_in(METRICS).items():
        assert entry.doc and entry.requires, name
        assert set(entry.requires) <= set(GO2_STATE) or set(entry.requires) <= set(HANDS_STATE), name


@pytest.mark.unit
def test_batched_equals_one_at_a_time():
    rng = np.random.default_rng(3)
    seg = {name: rng.normal(size=(5, 24, *STATE[name].shape)) for name in STATE}
    for name in ("feet_contacts", "base_contact", "collisions"):
        seg[name] = (seg[name] > 0).astype(np.float64)
    for name in built_in(METRICS):
        together = compute(name, seg, DT)
        assert together.shape == (5,) and together.dtype == np.float64, name
        alone = [episode_metric(name, {k: v[b] for k, v in seg.items()}, DT) for b in range(5)]
        np.testing.assert_allclose(together, alone, err_msg=name)


@pytest.mark.unit
def test_episode_helpers():
    bound_ep = {"feet_contacts": np.asarray(BOUND, dtype=np.float32)}
    trot_ep = {"feet_contacts": np.asarray(TROT[:18], dtype=np.float32)}  # episodes of different lengths
    assert episode_metric("sync_error", trot_ep, DT) == pytest.approx(4 / 3)
    np.testing.assert_allclose(episode_metrics("sync_error", [bound_ep, trot_ep], DT), [0.0, 4 / 3])
    np.testing.assert_allclose(episode_metrics("contact_fraction", [bound_ep], DT, {"foot": "FL"}), [0.5])


@pytest.mark.unit
def test_clear_errors():
    seg = {"feet_contacts": batch(BOUND)}
    with pytest.raises(KeyError, match="needs state variable"):
        compute("velocity_error", seg, DT)
    with pytest.raises(ValueError, match="no parameter 'treshold'"):
        compute("upright", {"projected_gravity": batch([[0, 0, -1.0]])}, DT, {"treshold": 0.5})
    with pytest.raises(ValueError, match="foot must be one of"):
        compute("contact_fraction", seg, DT, {"foot": "left"})
    with pytest.raises(KeyError, match="unknown metric"):
        compute("sync_eror", seg, DT)


@pytest.mark.integration
def test_touchdowns_are_counted_as_the_backend_counts_them() -> None:
    """cadence / touchdown_rate filter contact over two steps as the backends' feet_touchdown does: on a real
    MuJoCo rollout the counts agree, up to the segment's first step (whose previous step it cannot see)."""
    from lapp_cli.env import TaskEnv

    spec = load_task(TASKS / "plane.toml", ["sim.num_envs=6", "sim.seed=3", "sim.commands.lin_vel_x=[0.0, 0.0]"])
    env = TaskEnv(spec, obs_noise=False)
    try:
        gen = torch.Generator().manual_seed(0)
        contacts, touchdowns = [env.state["feet_contacts"].clone()], [env.state["feet_touchdown"].clone()]
        for k in range(150):  # a noisy open-loop trot: feet lift, land and flicker
            phase = torch.tensor([math.sin(0.6 * k), math.sin(0.6 * k + math.pi)])
            action = torch.zeros(6, 12)
            action[:, 1::3] = 1.2 * phase.repeat(2)[None, :] + 0.4 * torch.randn(6, 4, generator=gen)
            step = env.step(action)
            assert not step.dones.any()
            contacts.append(env.state["feet_contacts"].clone())
            touchdowns.append(env.state["feet_touchdown"].clone())
    finally:
        env.close()
    seg = {"feet_contacts": torch.stack(contacts, 1).numpy()}  # (envs, T, 4)
    counted = np.stack([METRICS.get("touchdown_rate").fn(seg, DT, foot=f) for f in ("FL", "FR", "RL", "RR")], 1)
    counted *= seg["feet_contacts"].shape[1] * DT  # back to counts
    backend = torch.stack(touchdowns, 1)[:, 1:].sum(1).numpy()
    assert backend.sum() > 50  # the feet do step
    extra = counted - backend
    assert ((extra >= -1e-6) & (extra <= 1 + 1e-6)).all(), (counted, backend)
    raw = ((seg["feet_contacts"][:, 1:] > 0.5) & (seg["feet_contacts"][:, :-1] < 0.5)).sum(1)
    assert (raw >= counted - 1e-6).all()
