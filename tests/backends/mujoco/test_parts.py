"""Packaged parts composed with mujoco.MjSpec: the two Shadow Hands of the manipulation tasks, their actuators,
palms and the task's own objects, at rest on MuJoCo and on warp."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from lapp_cli.env import TaskEnv
from lapp_cli.validate import load_task
from tests.conftest import ROOT, WARP_DEVICE

REPO = ROOT
TASKS = ("hand_over", "swing_cup", "kettle")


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


@pytest.mark.integration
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


@pytest.mark.integration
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


@pytest.mark.unit
def test_the_hands_need_their_package_and_say_how_to_get_it(monkeypatch: pytest.MonkeyPatch) -> None:
    from lapp_backends.mujoco import parts

    monkeypatch.setattr(parts.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(ModuleNotFoundError, match=r"gymnasium_robotics.*pip install"):
        parts.model_folder("gymnasium_robotics", "envs/assets/hand")
