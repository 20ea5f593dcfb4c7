"""Eval metrics on constructed episodes with answers known by construction (no simulator, no policy).

The registry metrics themselves are tested in test_metrics.py; here: what `lapp eval` builds on them —
metric names and what a task can compute, the summary over episodes, success rules, the episode recorder,
the evaluation spec, and the frame writers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lapp_cli.evaluation import metrics as em
from lapp_cli.evaluation.episodes import EpisodeRecorder
from lapp_cli.evaluation.policy import eval_spec
from lapp_cli.evaluation.render import GifSink, Mp4Sink, PngSink
from lapp_cli.metrics import METRICS
from lapp_cli.spec import SpecError
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task

from .conftest import TASKS

DT = 0.02


@pytest.fixture(scope="module")
def plane():
    return load_task(TASKS / "plane.toml")


@pytest.fixture(scope="module")
def backflip():
    return load_task(TASKS / "backflip.toml")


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


def test_all_expands_to_what_the_task_can_compute(plane, backflip) -> None:
    assert em.resolve("all", plane) == ["sync_error", "cadence", "backflip_rotation", "velocity_tracking", "gait",
                                        "fall_rate"]
    flip = em.resolve("all", backflip)
    assert "success_rate" in flip and "velocity_tracking" not in flip  # no velocity command when flipping
    assert em.resolve("gait, sync_error,gait", plane) == ["gait", "sync_error"]
    assert em.resolve(["cadence", "fall_rate"], plane) == ["cadence", "fall_rate"]


def test_unknown_or_uncomputable_metric_is_a_spec_error(plane, backflip) -> None:
    with pytest.raises(SpecError, match=r"unknown metric 'sync_eror' \(did you mean 'sync_error'\?\)"):
        em.resolve("sync_eror", plane)
    with pytest.raises(SpecError, match="success_rate is not defined for task 'plane'.*backflip"):
        em.resolve("success_rate", plane)
    with pytest.raises(SpecError, match="no velocity command"):
        em.resolve("velocity_tracking", backflip)
    with pytest.raises(SpecError, match="at least one metric"):
        em.resolve(" , ", plane)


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


def test_required_state_covers_rows_and_success_conditions(plane, backflip) -> None:
    assert {"feet_contacts", "feet_slip_speed"} <= set(em.required_state(["gait"], plane))
    assert {"base_lin_vel", "command"} <= set(em.required_state(["velocity_tracking"], plane))
    assert "base_contact" in em.required_state(["success_rate"], backflip)
    assert "base_contact" not in em.required_state(["success_rate"], plane)  # no rule there


# --- the summary over episodes --------------------------------------------------------------------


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


def test_fall_rate_and_episodes_of_different_lengths(plane) -> None:
    eps = em.Episodes([episode(n) for n in (10, 50, 50, 50)], np.array([True, False, False, False]), DT)
    out = em.summarize(["fall_rate", "backflip_rotation"], eps, plane)
    assert out["fall_rate"]["mean"] == 0.25 and out["fall_rate"]["values"] == [1.0, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(out["episode_length"]["values"], [0.2, 1.0, 1.0, 1.0])
    assert out["backflip_rotation"]["max"] == 0.0


def flip(turns: float, steps: int = 150, settle: int = 50) -> np.ndarray:
    """Pitch (rad) rotating backwards (nose up = negative) by ``turns`` then holding still."""
    return np.concatenate([np.linspace(0.0, -2 * math.pi * turns, steps), np.full(settle, -2 * math.pi * turns)])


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


# --- the recorder ---------------------------------------------------------------------------------


def test_recorder_keeps_each_envs_first_episode_as_the_step_produced_it() -> None:
    rec = EpisodeRecorder(["base_height", "feet_contacts"], num_envs=3, max_steps=5,
                          schema=schema_for("go2"))
    done_at = {0: 2, 1: 3}  # env 2 never finishes: cut at max_steps
    for t in range(8):
        state = {"base_height": torch.full((3, 1), float(t)), "feet_contacts": torch.full((3, 4), float(t % 2))}
        dones = torch.tensor([done_at.get(i) == t for i in range(3)])
        rec.on_step(state, dones)
        if dones.any():
            rec.on_reset(dones.nonzero().flatten())
    eps = rec.episodes()
    assert [len(e["base_height"]) for e in eps] == [3, 4, 5]
    assert eps[0]["base_height"][:, 0].tolist() == [0, 1, 2]  # the final (done) step is in, nothing after
    assert eps[1]["base_height"][:, 0].tolist() == [0, 1, 2, 3]
    assert eps[2]["feet_contacts"].shape == (5, 4)
    assert not rec.active.any()


# --- the evaluation spec --------------------------------------------------------------------------


def test_eval_spec_fixes_the_command_and_turns_randomisation_off(plane, backflip) -> None:
    rough = load_task(TASKS / "plane.toml", ["sim.randomization.friction=[0.5, 1.2]",
                                             "sim.randomization.push_interval_s=5.0"])
    spec = eval_spec(rough, num_envs=7)
    assert spec.sim.num_envs == 7 and spec.sim.commands.lin_vel_x == (1.5, 1.5)
    assert spec.sim.commands.lin_vel_y == (0.0, 0.0) and spec.sim.commands.ang_vel_yaw == (0.0, 0.0)
    assert spec.sim.randomization.friction is None and spec.sim.randomization.push_interval_s is None
    assert rough.sim.randomization.friction == (0.5, 1.2), "the run's spec must not change"
    assert eval_spec(rough, 1, randomize=True).sim.randomization.friction == (0.5, 1.2)
    assert eval_spec(plane, 1, command=0.8).sim.commands.lin_vel_x == (0.8, 0.8)
    assert eval_spec(load_task(TASKS / "stairs.toml"), 1).sim.commands.lin_vel_x == (1.0, 1.0)
    flipping = eval_spec(backflip, 1)
    assert not flipping.sim.commands.enabled and flipping.sim.randomization.air_start_fraction == 0.0


# --- frame writers --------------------------------------------------------------------------------


def frames(n: int, w: int = 64, h: int = 48) -> list[np.ndarray]:
    out = []
    for k in range(n):
        f = np.zeros((h, w, 3), dtype=np.uint8)
        f[:, :, 2] = 90
        f[10:30, 4 * k:4 * k + 12] = (230, 120, 20)  # a box moving right
        out.append(f)
    return out


def test_frame_writers_round_trip(tmp_path) -> None:
    import imageio.v2 as imageio
    from PIL import Image

    png = PngSink(tmp_path / "png")
    gif = GifSink(tmp_path / "a.gif", fps=10)
    mp4 = Mp4Sink(tmp_path / "a.mp4", fps=10)
    shots = frames(8, w=64, h=48)
    for sink in (png, gif, mp4):
        for f in shots:
            sink.add(f)
        sink.close()
    files = sorted((tmp_path / "png").glob("frame_*.png"))
    assert len(files) == 8 and np.array_equal(np.asarray(Image.open(files[3])), shots[3])
    with Image.open(tmp_path / "a.gif") as img:
        assert img.n_frames == 8 and img.info["duration"] == 100
    reader = imageio.get_reader(tmp_path / "a.mp4")
    decoded = list(reader.iter_data())
    reader.close()
    assert len(decoded) == 8 and decoded[0].shape == (48, 64, 3)
    assert np.abs(decoded[5].astype(int) - shots[5]).mean() < 12  # lossy, but the same picture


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
