"""Bimanual manipulation end to end: the paper's three tasks (Hand Over, Swing Cup, Kettle) trained,
evaluated and rendered by lapp; task files the scene or the backend cannot hold are one line."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import LAPP, ROOT

pytestmark = pytest.mark.e2e


REPO = ROOT
TASKS = ("hand_over", "swing_cup", "kettle")
TINY = ["train.iterations=2", "sim.num_envs=8", "preference.initial_pairs=24", "preference.dataset_size=28",
        "preference.ensemble_size=2", "preference.keep=2", "preference.n_min=2", "preference.n_max=3",
        "preference.background=false", "ppo.actor_hidden=[32, 32]", "ppo.critic_hidden=[32, 32]",
        "ppo.num_steps_per_env=12", "ppo.num_mini_batches=2"]


def test_a_task_reading_an_object_its_scene_lacks_is_one_clear_error(tmp_path: Path) -> None:
    shutil.copytree(REPO / "prompts", tmp_path / "prompts")
    text = (REPO / "tasks" / "hand_over.toml").read_text()
    spout = "[state.predictor]\nspout_pos = { order = 60 }\n"
    (tmp_path / "bad.toml").write_text(text.replace("[state.predictor]\n", spout))
    (tmp_path / "empty.toml").write_text(text.replace('robot = "shadow_hands"', 'robot = "shadow_hands"\n'
                                                      'objects.table = { pos = [0, 0, 0], geoms = [] }', 1))
    for name, key, message in (("bad.toml", "state.predictor.spout_pos", "no site 'spout'"),
                               ("empty.toml", "sim.objects.table.geoms", "at least 1 item")):
        out = subprocess.run([LAPP, "train", name], cwd=tmp_path, capture_output=True, text=True, timeout=120)
        assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
        assert key in out.stderr and message in out.stderr, out.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("task", TASKS)
def test_each_task_trains_two_iterations_and_reports_its_success_rate(task: str, tmp_path: Path) -> None:
    args = [LAPP, "train", str(REPO / "tasks" / f"{task}.toml"), "--run-dir", str(tmp_path / "runs"),
            *[a for s in TINY for a in ("--set", s)]]
    out = subprocess.run(args, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "24 usable" in out.stdout and "it 2/2" in out.stdout
    run = next((tmp_path / "runs" / task).iterdir())
    shown = subprocess.run([LAPP, "eval", str(run), "--metric", "success_rate", "--episodes", "4", "--json"],
                           capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert shown.returncode == 0, shown.stdout + shown.stderr
    rate = json.loads(shown.stdout)["metrics"]["success_rate"]["mean"]  # type: ignore[index]
    assert 0.0 <= rate <= 1.0
    if task == "swing_cup":  # two iterations do not turn a cup half a turn
        assert rate == 0.0
    if task == "hand_over":
        played = subprocess.run([LAPP, "play", str(run), "--frames", str(tmp_path / "frames"), "--seconds", "0.04",
                                 "--width", "320", "--height", "240"], capture_output=True, text=True, timeout=300)
        assert played.returncode == 0, played.stdout + played.stderr
        assert_hands_and_ball_in(next((tmp_path / "frames").glob("*.png")))


def assert_hands_and_ball_in(png: Path) -> None:
    from PIL import Image

    frame = np.asarray(Image.open(png).convert("RGB")).astype(int)
    red = (frame[..., 0] > 150) & (frame[..., 1] < 110) & (frame[..., 2] < 110)  # the ball's colour
    white = frame.min(axis=-1) > 180  # the hands' meshes: the two forearms lie at opposite ends of the view
    assert red.sum() > 30, red.sum()
    cols = np.flatnonzero(white.any(axis=0))
    assert white.sum() > 2000 and cols.max() - cols.min() > 110, (white.sum(), cols.min(), cols.max())


def test_pybullet_refuses_the_hands_with_one_line(tmp_path: Path) -> None:
    shutil.copytree(REPO / "prompts", tmp_path / "prompts")
    text = (REPO / "tasks" / "hand_over.toml").read_text()
    (tmp_path / "task.toml").write_text(text.replace('backend = "mujoco"', 'backend = "pybullet"'))
    out = subprocess.run([LAPP, "tasks", "validate", "task.toml"], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "sim.robot" in lines[0] and "runs on mujoco" in lines[0], lines
