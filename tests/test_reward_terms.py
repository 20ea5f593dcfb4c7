"""Each env-reward term on a hand-built state equals its formula, computed independently with numpy."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from lapp_cli.rewards import REWARD_TERMS
from lapp_cli.state import schema_for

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


def test_every_registered_term_has_a_formula_test():
    assert set(REWARD_TERMS) == set(FORMULAS)


@pytest.mark.parametrize("name", sorted(FORMULAS))
def test_term_matches_formula(name):
    params, formula = FORMULAS[name]
    for seed in (0, 1):
        s = random_state(seed)
        np.testing.assert_allclose(evaluate(name, s, **params), formula(s).astype(np.float64),
                                   rtol=2e-5, atol=2e-5, err_msg=name)


def test_requires_name_state_variables():
    for name, entry in REWARD_TERMS.items():
        assert entry.requires, name
        assert set(entry.requires) <= set(GO2_STATE) or set(entry.requires) <= set(HANDS_STATE), name
        assert entry.doc, name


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


def test_feet_air_time_hand_cases():
    fn = REWARD_TERMS.get("feet_air_time").fn
    # FL lands after 0.8 s, RR after 0.3 s, FR/RL in the air (their stale flight times must not count).
    base = {"feet_touchdown": [1, 0, 0, 1], "feet_last_air_time": [0.8, 2.0, 2.0, 0.3]}
    moving = one_env(command=[1.0, 0.0, 0.0], **base)
    assert fn(moving, offset=0.5, min_command=0.1).item() == pytest.approx((0.8 - 0.5) + (0.3 - 0.5))
    standing = one_env(command=[0.05, 0.05, 1.0], **base)
    assert fn(standing, offset=0.5, min_command=0.1).item() == 0.0


def test_stumble_hand_cases():
    fn = REWARD_TERMS.get("stumble").fn
    forces = [[4.0, 3.0, 0.5],   # |F_xy| = 5.0, not above 5: no
              [4.0, 3.1, 0.5],   # above 5 while unloaded: yes
              [10.0, 0.0, 1.0],  # loaded to 1 N: no
              [0.0, -6.0, -0.9]]  # pulled sideways, |F_z| < 1: yes
    assert fn(one_env(feet_contact_forces=forces), horizontal_min=5.0, vertical_max=1.0).item() == 2.0


def test_gait_terms_hand_cases():
    sync, lack = REWARD_TERMS.get("diag_sync").fn, REWARD_TERMS.get("foot_usage_lack").fn
    trot = one_env(feet_contacts=[1, 0, 0, 1])
    bound = one_env(feet_contacts=[1, 1, 0, 0])
    assert sync(trot).item() == 1.0 and sync(bound).item() == 0.0
    assert lack(trot).item() == 2.0 and lack(one_env(feet_contacts=[0, 0, 0, 0])).item() == 4.0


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


def test_importing_rewards_does_not_import_torch():
    code = ("import sys, lapp_cli.rewards, lapp_cli.rewards.compose, lapp_cli.metrics, lapp_cli.state, "
            "lapp_cli.observations; assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)
