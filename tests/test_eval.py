"""eval, compare, play, plot and export on real tiny runs (real MuJoCo, real rsl_rl checkpoints)."""

from __future__ import annotations

import io
import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from rich.console import Console
from tensordict import TensorDict

from lapp_cli.evaluation.commands import run_compare, run_eval, run_export, run_plot
from lapp_cli.evaluation.policy import load_policy
from lapp_cli.spec import SpecError
from lapp_cli.training.loop import Trainer
from lapp_cli.training.run import _new_run
from lapp_cli.training.rundir import RunDir
from lapp_cli.validate import load_task

from .conftest import LAPP, ROOT, TASKS
from .test_training import SMALL

# Short episodes keep every rollout quick; normalisation on, so the export must carry it.
TINY = [*SMALL, "train.iterations=2", "train.save_interval=1", "sim.episode_length_s=1.0",
        "ppo.empirical_normalization=true"]


def train(root: Path, *extra: str) -> RunDir:
    torch.set_num_threads(1)
    spec = load_task(TASKS / "plane.toml", [*TINY, f"train.run_dir={str(root)!r}", *extra])
    trainer = Trainer(spec, _new_run(spec), log=lambda _msg: None)
    trainer.train()
    return trainer.run


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[RunDir, RunDir]:
    root = tmp_path_factory.mktemp("evalruns")
    return train(root), train(root, "preference.enabled=false", "sim.seed=1")


@pytest.fixture(scope="module")
def lapp_run(runs: tuple[RunDir, RunDir]) -> RunDir:
    return runs[0]


def lapp(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=ROOT, capture_output=True, text=True, timeout=180)


def recorded() -> tuple[Console, io.StringIO]:
    buf = io.StringIO()
    return Console(file=buf, width=200, highlight=False), buf


# --- eval / compare -------------------------------------------------------------------------------


def test_eval_json_through_the_console_script(lapp_run: RunDir) -> None:
    out = lapp("eval", str(lapp_run.path), "--metric", "all", "--episodes", "3", "--json")
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("\n") == 1, "--json prints one line and nothing else"
    result = json.loads(out.stdout)
    assert result["run"] == str(lapp_run.path) and result["checkpoint"] == 2 and result["task"] == "plane"
    assert result["command"] == 1.5 and result["episodes"] == 3
    metrics = result["metrics"]
    for label in ("sync_error", "cadence", "backflip_rotation", "velocity_error", "forward_velocity",
                  "contact_fraction_FL", "touchdown_rate_RR", "foot_slip", "fall_rate", "episode_length"):
        assert metrics[label]["n"] == 3 and len(metrics[label]["values"]) == 3, label
        assert all(np.isfinite(metrics[label]["values"])), label
    assert "success_rate" not in metrics  # not defined for plane: `all` leaves it out
    lengths = metrics["episode_length"]["values"]
    assert all(0.0 < x <= 1.0 + 1e-9 for x in lengths)  # one episode each, never longer than the spec's 1 s
    # the mean is the mean of the per-episode values, the spread their std
    v = np.array(metrics["velocity_error"]["values"])
    assert metrics["velocity_error"]["mean"] == pytest.approx(v.mean())
    assert metrics["velocity_error"]["std"] == pytest.approx(v.std())


def test_bad_eval_input_exits_2_with_a_clear_message(lapp_run: RunDir) -> None:
    out = lapp("eval", str(lapp_run.path), "--metric", "sync_error,gallop", "--json")
    assert out.returncode == 2 and out.stdout == ""
    assert "unknown metric 'gallop'" in out.stderr and "Traceback" not in out.stderr
    out = lapp("eval", str(lapp_run.path), "--metric", "success_rate")
    assert out.returncode == 2 and "not defined for task 'plane'" in out.stderr
    out = lapp("eval", str(lapp_run.path), "--metric", "gait", "--checkpoint", "7")
    assert out.returncode == 2 and "no checkpoint 7 (have: 1, 2)" in out.stderr
    with pytest.raises(SpecError, match="not a run directory"):
        run_eval(lapp_run.path / "checkpoints", "gait", recorded()[0])


def test_eval_is_deterministic_and_prints_a_table(lapp_run: RunDir) -> None:
    console, buf = recorded()
    assert run_eval(lapp_run.path, "velocity_tracking,fall_rate", console, episodes=2, json_out=True) == 0
    first = json.loads(buf.getvalue())
    console, buf = recorded()
    run_eval(lapp_run.path, "velocity_tracking,fall_rate", console, episodes=2, json_out=True)
    assert json.loads(buf.getvalue())["metrics"] == first["metrics"]  # mean action, no noise, fixed seed
    console, buf = recorded()
    assert run_eval(lapp_run.path, "gait", console, episodes=2, checkpoint="1", command=0.5) == 0
    text = buf.getvalue()
    assert "checkpoint 1" in text and "command 0.5 m/s" in text
    for label in ("contact_fraction_FL", "touchdown_rate_RL", "foot_slip_RR", "foot_slip"):
        assert label in text


def test_episode_ends_script_lists_the_episodes_eval_scores(lapp_run: RunDir) -> None:
    console, buf = recorded()
    run_eval(lapp_run.path, "fall_rate", console, episodes=4, json_out=True)
    metrics = json.loads(buf.getvalue())["metrics"]
    script = [sys.executable, str(ROOT / "experiments" / "episode_ends.py"), str(lapp_run.path), "--episodes", "4"]
    out = subprocess.run(script, capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    rows = [line.split(" | ") for line in out.stdout.splitlines()[1:-1]]
    assert len(rows) == 4
    assert [float(r[1]) for r in rows] == pytest.approx(metrics["episode_length"]["values"], abs=0.006)
    falls = sum(r[5] == "fell" for r in rows)
    assert falls == round(metrics["fall_rate"]["mean"] * 4)
    assert out.stdout.splitlines()[-1].startswith(f"fell in {falls} of 4; dx ")
    assert all(r[4] == "+0.00 / +0.00 / +0.00" for r in rows)  # the plane's ground is flat at 0
    bad = subprocess.run([*script, "--checkpoint", "7"], capture_output=True, text=True, timeout=180)
    assert bad.returncode == 2 and "no checkpoint 7" in bad.stderr and "Traceback" not in bad.stderr


def test_eval_state_is_the_run_policy_at_a_fixed_command(lapp_run: RunDir) -> None:
    with load_policy(lapp_run, "latest", num_envs=2, command=0.7) as lp:
        assert lp.iteration == 2 and not lp.env.obs_noise
        np.testing.assert_allclose(lp.env.state["command"].numpy(), [[0.7, 0.0, 0.0]] * 2, rtol=1e-6)
        saved = torch.load(lp.checkpoint / "policy.pt", weights_only=False)["actor_state_dict"]
        for name, value in lp.policy.state_dict().items():
            assert torch.equal(value, saved[name]), name
        obs = lp.vecenv.get_observations()
        with torch.inference_mode():
            assert torch.equal(lp.policy(obs), lp.policy(obs))  # the mean, not a sample


def test_compare_one_row_per_run(runs: tuple[RunDir, RunDir]) -> None:
    paths = [str(r.path) for r in runs]
    console, buf = recorded()
    assert run_compare(paths, "sync_error,velocity_tracking", console, episodes=2, json_out=True) == 0
    result = json.loads(buf.getvalue())
    assert [r["run"] for r in result["runs"]] == paths and result["metric"] == "sync_error,velocity_tracking"
    assert all(set(r["metrics"]) == {"sync_error", "velocity_error", "forward_velocity"} for r in result["runs"])
    console, buf = recorded()
    run_compare(paths, "sync_error", console, episodes=2)
    rows = [line for line in buf.getvalue().splitlines() if line.startswith("│ plane/")]
    assert len(rows) == 2 and all("±" in row for row in rows)
    with pytest.raises(SpecError, match="success_rate is not defined"):
        run_compare(paths, "success_rate", console)


# --- play -----------------------------------------------------------------------------------------


def test_play_renders_frames_that_show_the_robot_moving(lapp_run: RunDir, tmp_path: Path) -> None:
    # a known scene: the robot dropped from 0.8 m onto the plane, seen by the tracking camera
    out = lapp("play", str(lapp_run.path), "--frames", str(tmp_path / "frames"), "--seconds", "0.6",
               "--fps", "25", "--width", "320", "--height", "240", "--set", "sim.init.base_height=0.8")
    assert out.returncode == 0, out.stderr
    files = sorted((tmp_path / "frames").glob("frame_*.png"))
    assert len(files) == 1 + 15  # the start, then every second policy step of 30
    shots = [np.asarray(Image.open(f).convert("RGB"), dtype=np.int16) for f in files]
    for shot in shots:
        assert shot.shape == (240, 320, 3)
        assert shot.std() > 20, "blank frame"
        dark = (shot.max(axis=-1) < 90) & (shot.max(axis=-1) > 20)  # the robot is dark, the ground light
        assert 0.005 < dark.mean() < 0.5, "no robot in view"
    steps = [np.abs(a - b).mean() for a, b in itertools.pairwise(shots)]
    assert min(steps) > 0.1, "consecutive frames identical: nothing moved"
    assert np.abs(shots[0] - shots[-1]).mean() > 2.0


def test_play_writes_an_mp4(lapp_run: RunDir, tmp_path: Path) -> None:
    import imageio.v2 as imageio

    video = tmp_path / "clip.mp4"
    out = lapp("play", str(lapp_run.path), "--video", str(video), "--seconds", "0.4", "--width", "320",
               "--height", "240")
    assert out.returncode == 0, out.stderr
    assert "OpenGL" in out.stdout and str(video) in out.stdout.replace("\n", "")
    reader = imageio.get_reader(video)
    decoded = list(reader.iter_data())
    assert reader.get_meta_data()["fps"] == 25.0
    reader.close()
    assert len(decoded) == 1 + 10 and decoded[0].shape == (240, 320, 3) and decoded[0].std() > 20


# --- plot -----------------------------------------------------------------------------------------


def test_plot_writes_the_three_figures(runs: tuple[RunDir, RunDir], tmp_path: Path) -> None:
    lapp_run, baseline = runs
    console, _ = recorded()
    assert run_plot(lapp_run.path, console, out=tmp_path / "lapp") == 0
    sizes = {"gait.png": (1000, 360), "base.png": (1000, 560), "learning_curves.png": (1300, 750)}
    for name, size in sizes.items():
        with Image.open(tmp_path / "lapp" / name) as img:
            assert img.size == size, name
            assert np.asarray(img.convert("L")).std() > 10, f"{name} is blank"
    assert run_plot(baseline.path, console, out=tmp_path / "ppo") == 0  # no preference curves: still drawn
    assert {p.name for p in (tmp_path / "ppo").iterdir()} == set(sizes)
    assert run_plot(lapp_run.path, console) == 0
    assert (lapp_run.path / "plots" / "gait.png").is_file()


# --- export ---------------------------------------------------------------------------------------


def test_export_matches_the_torch_policy_on_any_batch(lapp_run: RunDir, tmp_path: Path) -> None:
    import onnxruntime as ort

    console, _ = recorded()
    onnx_file, ts_file = tmp_path / "policy.onnx", tmp_path / "policy.pt"
    assert run_export(lapp_run.path, "onnx", console, out=onnx_file) == 0
    assert run_export(lapp_run.path, "torchscript", console, out=ts_file) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["policy.onnx", "policy.onnx.json", "policy.pt",
                                                          "policy.pt.json"]  # one file each, no .onnx.data
    session = ort.InferenceSession(str(onnx_file), providers=["CPUExecutionProvider"])
    assert isinstance(session.get_inputs()[0].shape[0], str)  # a symbolic batch axis
    scripted = torch.jit.load(str(ts_file))
    with load_policy(lapp_run, "latest", num_envs=1) as lp:
        normaliser = lp.policy.obs_normalizer
        assert normaliser.count > 0 and not torch.allclose(normaliser.mean, torch.zeros_like(normaliser.mean))
        gen = torch.Generator().manual_seed(3)
        for batch in (1, 7):
            obs = torch.randn(batch, lp.env.obs_builder.dim, generator=gen) * 2.0
            with torch.inference_mode():
                want = lp.policy(TensorDict({"policy": obs, "critic": obs}, batch_size=[batch])).numpy()
            got_onnx = session.run(["actions"], {"obs": obs.numpy()})[0]
            np.testing.assert_allclose(got_onnx, want, atol=1e-5)
            np.testing.assert_allclose(scripted(obs).detach().numpy(), want, atol=1e-6)
        spec = lp.trained
    info = json.loads((tmp_path / "policy.onnx.json").read_text())
    layout = info["observation"]["layout"]
    assert [e["name"] for e in layout] == [t.name for t in spec.observation.policy]
    assert sum(e["size"] for e in layout) == info["input"]["shape"][1] == info["observation"]["dim"]
    assert all(a["start"] + a["size"] == b["start"] for a, b in itertools.pairwise(layout))
    assert info["observation"]["normalization"] == "inside the model"
    assert len(info["default_joint_pos"]) == 12 and info["default_joint_pos"]["FL_thigh_joint"] == pytest.approx(0.8)
    assert info["pd_gains"]["kp"] == spec.sim.control.kp and info["pd_gains"]["kd"] == spec.sim.control.kd
    assert info["action"]["scale"] == 0.25 and info["control"]["rate_hz"] == pytest.approx(50.0)
    assert info["commands"]["lin_vel_x"] == [0.0, 1.5]  # the training range (plane.toml), not the eval command
    with pytest.raises(SpecError, match="unknown format 'tflite'"):
        run_export(lapp_run.path, "tflite", console)


def test_new_commands_are_listed_in_help() -> None:
    out = lapp("--help")
    assert out.returncode == 0
    for name in ("eval", "compare", "play", "plot", "export"):
        assert name in out.stdout
