"""Bimanual manipulation: two packaged Shadow Hands composed with mujoco.MjSpec, the task's own objects, the
paper's three tasks (Hand Over, Swing Cup, Kettle) as task files, trained, evaluated and rendered by lapp."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from lapp_cli.env import TaskEnv
from lapp_cli.evaluation.metrics import success_rule
from lapp_cli.validate import load_task

from .conftest import LAPP, WARP_DEVICE

REPO = Path(__file__).resolve().parents[1]
TASKS = ("hand_over", "swing_cup", "kettle")
TINY = ["train.iterations=2", "sim.num_envs=8", "preference.initial_pairs=24", "preference.dataset_size=28",
        "preference.ensemble_size=2", "preference.keep=2", "preference.n_min=2", "preference.n_max=3",
        "preference.background=false", "ppo.actor_hidden=[32, 32]", "ppo.critic_hidden=[32, 32]",
        "ppo.num_steps_per_env=12", "ppo.num_mini_batches=2"]


def env_of(task: str, *sets: str) -> TaskEnv:
    return TaskEnv(load_task(REPO / "tasks" / f"{task}.toml", ["sim.num_envs=4", *sets]), obs_noise=False)


def deepest_penetration(env: TaskEnv, row: int) -> float:
    """The deepest contact of env ``row`` between a hand and anything else, m (0 when none overlaps), by
    MuJoCo's own collision at the pose the backend reached."""
    backend = env.backend
    model, data = backend.model, mujoco.MjData(backend.model)
    if hasattr(backend, "batch"):
        backend.batch.get_data(row, data)
    else:  # warp: its pose and goal markers, read back from the device
        data.qpos[:], data.mocap_pos[:] = backend._qpos[row].cpu().numpy(), backend._mocap_pos[row].cpu().numpy()
    mujoco.mj_forward(model, data)
    hand = {b for b in range(model.nbody) if model.body(b).name.startswith(("right/", "left/"))}
    pairs = [(data.contact[i].dist, data.contact[i].geom1, data.contact[i].geom2) for i in range(data.ncon)]
    depths = [-dist for dist, a, b in pairs if (model.geom_bodyid[a] in hand) != (model.geom_bodyid[b] in hand)]
    return max([0.0, *depths])


@pytest.mark.parametrize("backend", ["mujoco", "warp"])
@pytest.mark.parametrize("task", TASKS)
def test_the_scene_holds_still_under_zero_action(task: str, backend: str) -> None:
    if backend == "warp":
        pytest.importorskip("mujoco_warp", reason="the warp extra is not installed")
    env = env_of(task, f"sim.backend='{backend}'", f"sim.warp_device='{WARP_DEVICE}'")
    try:
        start = env.state["object_pos"].clone()
        zero = torch.zeros(env.num_envs, env.num_actions)
        for _ in range(50):  # 1 s
            step = env.step(zero)
            assert not step.terminated.any(), f"{task}: the object fell with the hands at rest"
        moved = (env.state["object_pos"] - start).norm(dim=1)
        assert torch.isfinite(env.state["object_pos"]).all()
        # the ball rolls into the cup of the palm; the cup and the kettle stand where they were put
        assert moved.max() < (0.06 if task == "hand_over" else 0.01), moved
        assert max(deepest_penetration(env, r) for r in range(env.num_envs)) < 0.005
        assert (env.state["joint_pos"][:, -6:].abs() < 0.01).all()  # the mounts hold their pose
    finally:
        env.close()


def test_the_scene_is_two_shadow_hands_with_their_own_actuators_and_the_paper_palms() -> None:
    env = env_of("hand_over")
    try:
        model = env.backend.model
        assert env.num_actions == 46 and model.nu == 46  # 20 actuated joints per hand, 3 mount axes per hand
        assert model.actuator("right/A_FFJ1").gainprm[0] == pytest.approx(1.0)  # the packaged gains
        assert model.ntendon == 88  # both hands' tendons (coupled distal joints) came with them
        np.testing.assert_allclose(env.state["right_palm"][0].numpy(), [0.0, -0.29, 0.49], atol=2e-3)
        np.testing.assert_allclose(env.state["left_palm"][0].numpy(), [0.0, -0.64, 0.54], atol=2e-3)
        tips = env.state["right_fingertips"][0].numpy()
        assert (tips[:, 1] < -0.35).all()  # the right hand's fingers point at the left hand
        # fingertip distances are read from the same simulator points as the positions
        gap = np.linalg.norm(tips - env.state["object_pos"][0].numpy(), axis=1)
        np.testing.assert_allclose(env.state["right_tips_to_object"][0].numpy(), gap, atol=1e-5)
        action = torch.zeros(env.num_envs, env.num_actions)
        action[:, -4] = 0.1  # the right mount's z target, 0.5 x 0.1 = 5 cm up, with the ball in the palm
        for _ in range(50):
            assert not env.step(action).terminated.any()
        assert env.state["joint_pos"][:, -4].mean() == pytest.approx(0.05, abs=0.005)
        assert env.state["right_palm"][0, 2] == pytest.approx(0.49 + 0.05, abs=0.005)
    finally:
        env.close()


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


def test_the_hands_need_their_package_and_say_how_to_get_it(monkeypatch: pytest.MonkeyPatch) -> None:
    from lapp_backends.mujoco import parts

    monkeypatch.setattr(parts.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ModuleNotFoundError, match=r"gymnasium_robotics.*pip install"):
        parts.model_folder("gymnasium_robotics", "envs/assets/hand")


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


def test_the_appendix_terms_rise_toward_their_goals() -> None:
    from lapp_cli.metrics.manipulation import rotation_to_yaw
    from lapp_cli.rewards import REWARD_TERMS

    def term(name: str, **state: list) -> np.ndarray:
        entry = REWARD_TERMS.get(name)
        tensors = {k: torch.tensor(v, dtype=torch.float32) for k, v in state.items()}
        return entry.fn(tensors, **entry.resolve_params({})).numpy()

    near_far = [[0.0], [0.05], [0.3]]
    toss = term("goal_proximity", object_goal_distance=near_far)
    assert toss[0] == pytest.approx(1.0) and toss[0] > toss[1] > toss[2] > 0
    quats = [yaw(-math.pi / 2), yaw(0.0), yaw(math.pi / 2)]  # at the goal, a quarter turn off, half a turn off
    np.testing.assert_allclose(term("cup_orientation_gap", object_quat=quats), [0.0, 0.5, 1.0], atol=1e-5)
    np.testing.assert_allclose(rotation_to_yaw(np.array(quats), -math.pi / 2), [0.0, math.pi / 2, math.pi],
                               atol=1e-3)
    grasp = term("handle_grasp", left_palm_to_left_handle=near_far, right_palm_to_right_handle=near_far)
    assert grasp[0] == pytest.approx(1.0) and grasp[0] > grasp[2]
    np.testing.assert_array_equal(term("spout_over_container", spout_to_container=near_far), [1.0, 1.0, 0.0])
    # the Hand Over catch term as the appendix writes it compares the goal position with the ball's velocity:
    # for the paper's goal, 0.84 m from the origin, it stays near 0 whatever the ball does
    still = term("catch_as_written", goal_pos=[[0.0, -0.64, 0.54]], object_lin_vel=[[0.0, 0.0, 0.0]])
    assert still[0] < 1e-20


def test_pybullet_refuses_the_hands_with_one_line(tmp_path: Path) -> None:
    shutil.copytree(REPO / "prompts", tmp_path / "prompts")
    text = (REPO / "tasks" / "hand_over.toml").read_text()
    (tmp_path / "task.toml").write_text(text.replace('backend = "mujoco"', 'backend = "pybullet"'))
    out = subprocess.run([LAPP, "tasks", "validate", "task.toml"], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)
    assert out.returncode == 2 and "Traceback" not in out.stderr, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "sim.robot" in lines[0] and "runs on mujoco" in lines[0], lines
