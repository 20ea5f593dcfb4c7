"""Paper-exact mode: `profile = "paper"` (`lapp train --paper`) resolves to the paper's choices over any task
file, --set still wins, both prompt styles exist for every task, and the state the paper's prompts assume."""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

import pytest
import torch
from lapp_backends.common import StepHistory, start_episodes, update_previous_step_entries

from lapp_cli.prompts import PromptBuilder, template_path, template_problems
from lapp_cli.spec.profiles import PROFILES, flat
from lapp_cli.validate import load_task

from .conftest import LAPP, SMALL, TASKS

TASK_FILES = sorted(TASKS.glob("*.toml"))


def resolved(spec: object, dotted: str) -> object:
    node = spec
    for part in dotted.split("."):
        node = getattr(node, part)
    return node


@pytest.mark.parametrize("task", TASK_FILES, ids=lambda p: p.stem)
def test_the_paper_profile_sets_every_paper_choice_over_the_task_file(task: Path) -> None:
    spec = load_task(task, ['task.profile="paper"'])
    expected = flat(PROFILES["paper"])
    assert expected  # the table is not empty
    for key, value in expected.items():
        assert resolved(spec, key) == value, key
    assert spec.task.profile == "paper" and spec.model_dump()["task"]["profile"] == "paper"  # saved with the run
    default = load_task(task)
    ours = template_path(default)  # the task's own prompt, or the one of the task it varies (plane_transfer)
    assert template_path(spec).name == f"{ours.stem}.adaptive.md"
    assert default.task.profile == "lapp" and default.preference.attention == "banded"
    assert default.prompt.criteria == "staged" and ours.name in (f"{task.stem}.md", "plane.md")


def test_set_wins_over_the_profile_and_the_profile_over_the_task_file() -> None:
    cadence = TASKS / "cadence_high.toml"
    assert load_task(cadence).preference.heads == 4  # the task file's choice
    assert load_task(cadence, ['task.profile="paper"']).preference.heads == 8
    assert load_task(cadence, ['task.profile="paper"', "preference.heads=2"]).preference.heads == 2
    assert load_task(cadence, ["preference.heads=2", 'task.profile="paper"']).preference.heads == 2


@pytest.mark.parametrize("task", TASK_FILES, ids=lambda p: p.stem)
@pytest.mark.parametrize("criteria", ["staged", "adaptive"])
def test_both_prompt_styles_render_and_validate(task: Path, criteria: str) -> None:
    spec = load_task(task, [f'prompt.criteria="{criteria}"'])
    raw = template_path(spec).read_text()
    assert template_problems(raw, [v.name for v in spec.state.llm], None) == []
    system = PromptBuilder(spec).system(5)
    assert "{{" not in system and "Stage of training" in system
    staged = "Early on" in system
    assert staged == (criteria == "staged")
    assert ("Decide for yourself" in system) == (criteria == "adaptive")


def test_the_unwrapped_pitch_counts_on_through_a_full_backward_flip() -> None:
    """base_pitch_unwrapped falls by 2 pi over one backward turn, where the Euler pitch folds at 90 deg."""
    n, steps, rate = 2, 40, -2 * math.pi / 40  # one full backward turn in 40 steps
    state = {"projected_gravity": torch.zeros(n, 3), "last_projected_gravity": torch.zeros(n, 3),
             "base_ang_vel": torch.zeros(n, 3), "base_pitch_unwrapped": torch.zeros(n, 1),
             "actions": torch.zeros(n, 12)}

    def gravity(pitch: float) -> torch.Tensor:  # body-frame gravity of a pure pitch: (sin p, 0, -cos p)
        return torch.tensor([math.sin(pitch), 0.0, -math.cos(pitch)]).repeat(n, 1)

    state["projected_gravity"][:] = gravity(0.1)
    history = StepHistory.zeros(n, 12, 4)
    start_episodes(state, torch.arange(n), history)
    for k in range(1, steps + 1):
        state["last_projected_gravity"].copy_(state["projected_gravity"])  # as begin_step keeps it
        state["projected_gravity"][:] = gravity(0.1 + rate * k)
        update_previous_step_entries(state, history, 0.02)
    torch.testing.assert_close(state["base_pitch_unwrapped"][:, 0], torch.full((n,), 0.1 - 2 * math.pi))


def test_backflip_shows_the_llm_the_unwrapped_pitch() -> None:
    spec = load_task(TASKS / "backflip.toml")
    assert "base_pitch_unwrapped" in [v.name for v in spec.state.llm]
    assert "keep decreasing" in PromptBuilder(spec).system(5)


def test_paper_contact_thresholds_reach_the_named_state() -> None:
    from lapp_cli.env import TaskEnv

    for contact in ("norm", "vertical"):
        spec = load_task(TASKS / "plane.toml", ["sim.num_envs=2", f'sim.contact.foot_contact="{contact}"',
                                                "sim.contact.foot_force=1e6"])
        env = TaskEnv(spec, obs_noise=False)
        try:
            env.step(torch.zeros(2, 12))
            assert not env.state["feet_contacts"].any()  # no foot carries 1 MN: the threshold is the spec's
        finally:
            env.close()


def test_lapp_train_paper_records_the_profile(tmp_path: Path) -> None:
    items = [*SMALL, "train.iterations=2", "preference.layers=1", "preference.embed_dim=16",
             "preference.heads=2", "preference.seq_len=4"]
    out = subprocess.run([LAPP, "train", "plane", "--paper", "--run-dir", str(tmp_path),
                          *[a for item in items for a in ("--set", item)]], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    saved = next(tmp_path.glob("plane/*/spec.toml")).read_text()
    assert 'profile = "paper"' in saved and 'attention = "window"' in saved and 'criteria = "adaptive"' in saved
    assert "heads = 2" in saved  # --set won over the profile's 8


@pytest.mark.parametrize(("scale_by_dt", "clip"), [(True, False), (False, False), (True, True)])
def test_ppo_sees_the_env_reward_scaled_by_the_policy_step_and_clipped_when_asked(scale_by_dt: bool,
                                                                                  clip: bool) -> None:
    from lapp_cli.env import TaskEnv
    from lapp_cli.training.vecenv import LappVecEnv

    # a standing robot under a large constant penalty per step: r_E < 0 on every step
    spec = load_task(TASKS / "plane.toml", ["sim.num_envs=3", "reward.torques.weight=-1.0",
                                            f"ppo.scale_by_dt={str(scale_by_dt).lower()}",
                                            f"ppo.only_positive_env_reward={str(clip).lower()}"])
    env = TaskEnv(spec, obs_noise=False)
    try:
        vec = LappVecEnv(env, None)
        _, reward, _, _ = vec.step(torch.zeros(3, 12))
        r_e = vec.last_env_reward
        assert (r_e < 0).all()  # torques hold the stance: a penalty
        expected = r_e.clamp(min=0) if clip else r_e
        torch.testing.assert_close(reward, expected * (spec.sim.policy_dt if scale_by_dt else 1.0))
    finally:
        env.close()
