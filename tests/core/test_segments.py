"""Segment capture and pair sampling on constructed step streams (real numpy/torch arrays)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from lapp_cli.pairs import PairSet
from lapp_cli.segments import SegmentBuffer, buffer_for, capture_names
from lapp_cli.validate import load_task
from tests.conftest import TASKS

pytestmark = pytest.mark.unit


T = 6


def step_state(num_envs: int, step: int, episode: np.ndarray) -> dict[str, np.ndarray]:
    """'time' holds the global step, 'base_height' the env's episode number, 'base_lin_vel' the env id."""
    return {"time": np.full((num_envs, 1), step, dtype=np.float32),
            "base_height": episode[:, None].astype(np.float32),
            "base_lin_vel": np.repeat(np.arange(num_envs, dtype=np.float32)[:, None], 3, axis=1)}


def test_windows_are_the_last_T_steps_oldest_first() -> None:
    buf = SegmentBuffer(["time", "base_lin_vel"], num_envs=3, segment_length=T, dt=0.02)
    episode = np.zeros(3)
    for step in range(T + 4):
        buf.record(step_state(3, step, episode))
    assert buf.ready().all()
    win = buf.windows([0, 2])
    assert win["time"].shape == (2, T, 1) and win["time"].dtype == np.float32
    np.testing.assert_array_equal(win["time"][0, :, 0], np.arange(4, T + 4))
    np.testing.assert_array_equal(win["base_lin_vel"][:, 0, 0], [0, 2])


def test_torch_tensors_and_actions_go_in_numpy_comes_out() -> None:
    buf = SegmentBuffer(["base_height", "actions"], num_envs=2, segment_length=2, dt=0.02)
    for step in range(2):
        buf.record({"base_height": torch.full((2, 1), 0.3 + step)}, actions=torch.ones(2, 12) * step)
    win = buf.windows(np.arange(2))
    assert isinstance(win["actions"], np.ndarray) and win["actions"].shape == (2, 2, 12)
    np.testing.assert_allclose(win["base_height"][0, :, 0], [0.3, 1.3], rtol=1e-6)
    with pytest.raises(KeyError, match="feet_contacts"):
        SegmentBuffer(["feet_contacts"], 2, 2, dt=0.02).record({"base_height": torch.zeros(2, 1)})


def test_a_segment_never_spans_a_reset() -> None:
    rng = np.random.default_rng(0)
    n = 8
    buf = SegmentBuffer(["time", "base_height", "base_lin_vel"], n, T, dt=0.02, seed=1)
    episode = np.zeros(n)
    for step in range(200):
        buf.record(step_state(n, step, episode))
        done = rng.random(n) < 0.12  # episodes of random length, many shorter than T
        buf.end_episodes(torch.as_tensor(done))
        episode[done] += 1
        if step % 10 == 9:
            buf.end_iteration(step // 10)
            if buf.latest_count:
                eps = buf.latest["base_height"][..., 0]
                assert (eps == eps[:, :1]).all(), "a segment mixes two episodes"
                t = buf.latest["time"][..., 0]
                assert (np.diff(t, axis=1) == 1).all(), "a segment is not consecutive steps"
    pool = buf.sample_pairs(50, "full_process")
    eps = pool.segments["base_height"][..., 0]
    assert (eps == eps[..., :1]).all()


def test_finished_episodes_count_for_the_latest_iteration_and_ids_work() -> None:
    buf = SegmentBuffer(["time"], num_envs=2, segment_length=T, dt=0.02)
    for step in range(T + 1):
        buf.record({"time": np.full((2, 1), step)})
    buf.end_episodes(np.array([1]))  # env 1 ends; its full window is kept, its counter restarts
    assert buf.ready().tolist() == [True, False]
    buf.record({"time": np.full((2, 1), T + 1)})
    assert buf.end_iteration(0) == 2  # env 0's current window + env 1's finished one
    ends = sorted(buf.latest["time"][:, -1, 0].tolist())
    assert ends == [T, T + 1]


def test_latest_and_full_process_sources() -> None:
    n = 4
    buf = SegmentBuffer(["time"], n, T, dt=0.02, pool_size=10_000, seed=3)
    for it in range(10):
        for step in range(T):
            buf.record({"time": np.full((n, 1), it * T + step)})
        buf.end_iteration(it)
    latest = buf.sample_pairs(2, "latest")
    assert latest.iteration.tolist() == [9, 9]
    assert (latest.segments["time"][..., -1, 0] == 10 * T - 1).all()  # only windows ending now
    every = buf.sample_pairs(20, "full_process")
    assert len(np.unique(every.segments["time"][..., -1, 0])) > 3  # windows from many iterations
    assert buf.pool_count == 40
    with pytest.raises(ValueError, match="unknown pair source"):
        buf.sample_pairs(1, "everything")  # type: ignore[arg-type]


def test_reservoir_is_bounded_and_uniform_over_time() -> None:
    n, size = 50, 300
    buf = SegmentBuffer(["time"], n, 2, dt=0.02, pool_size=size, seed=7)
    for it in range(400):
        for _ in range(2):
            buf.record({"time": np.full((n, 1), it)})
        buf.end_iteration(it)
    assert buf.pool_count == size and buf.seen == 400 * n
    kept = buf._pool["time"][:, -1, 0]
    # uniform over iterations 0..399: mean ~199.5, sd of the mean ~115/sqrt(300) ~ 6.7
    assert abs(kept.mean() - 199.5) < 25
    assert (kept < 100).sum() > 40 and (kept >= 300).sum() > 40


def test_pairs_are_distinct_ids_unique_and_the_file_round_trips(tmp_path: Path) -> None:
    n = 5
    buf = SegmentBuffer(["time", "base_lin_vel"], n, T, dt=0.02, seed=0, meta={"task": "demo"})
    for step in range(T):
        buf.record({"time": np.full((n, 1), step), "base_lin_vel": np.arange(n * 3).reshape(n, 3)})
    buf.end_iteration(0)
    a = buf.sample_pairs(2)
    b = buf.sample_pairs(6)  # more than 5 segments allow without reuse: reused, never within a pair
    assert a.pair_id.tolist() == [0, 1] and b.pair_id.tolist() == list(range(2, 8))
    env = b.segments["base_lin_vel"][:, :, 0, 0]
    assert (env[:, 0] != env[:, 1]).all()
    assert len(np.unique(a.segments["base_lin_vel"][:, :, 0, 0])) == 4  # 2 pairs, 4 different segments
    path = a.save(tmp_path / "pairs.npz")
    back = PairSet.load(path)
    assert back.meta["dt"] == 0.02 and back.meta["task"] == "demo" and back.meta["source"] == "latest"
    np.testing.assert_array_equal(back.segments["time"], a.segments["time"])
    assert np.isnan(back.label).all()
    lone = SegmentBuffer(["time"], 1, T, dt=0.02)
    assert len(lone.sample_pairs(3)) == 0  # fewer than two segments: no pairs


def test_capture_names_cover_prompt_predictor_and_teacher_metrics() -> None:
    spec = load_task(TASKS / "plane.toml")
    names = capture_names(spec)
    for needed in ("command", "base_lin_vel", "feet_contacts", "projected_gravity", "feet_slip_speed"):
        assert needed in names
    assert len(names) == len(set(names))
    buf = buffer_for(spec, num_envs=3)
    assert spec.prompt.segment_length == buf.T and buf.dt == pytest.approx(spec.sim.policy_dt)


def test_torch_records_stay_on_the_device_and_match_numpy_records() -> None:
    """Tensors in: the rolling records are tensors on their device (host numpy only at end_iteration), and
    every window, candidate and pair is the same as with numpy in, including the bounded merge's draws."""
    rng = np.random.default_rng(3)
    steps = [(rng.normal(size=(5, 3)).astype(np.float32), rng.random(5) < 0.3) for _ in range(60)]
    out = {}
    for kind in ("numpy", "torch"):
        buf = SegmentBuffer(["base_lin_vel"], 5, 3, dt=0.02, seed=1)
        wrap = torch.as_tensor if kind == "torch" else (lambda a: a)
        for t, (x, done) in enumerate(steps):
            buf.record({"base_lin_vel": wrap(x)})
            buf.end_episodes(wrap(done) if t % 2 else np.flatnonzero(done))  # masks and ids
            if kind == "torch":
                assert isinstance(buf._ring["base_lin_vel"], torch.Tensor) and buf.device == torch.device("cpu")
        assert buf._finished_n <= 4 * 5  # the bounded merge ran (60 steps, no end_iteration)
        buf.end_iteration(0)
        out[kind] = (buf.latest["base_lin_vel"], buf.sample_pairs(3).segments["base_lin_vel"], buf.ready())
    for a, b in zip(out["numpy"], out["torch"], strict=True):
        assert isinstance(b, np.ndarray)
        np.testing.assert_array_equal(a, b)
