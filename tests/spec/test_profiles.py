"""Paper-exact mode: `profile = "paper"` (`lapp train --paper`) resolves to the paper's choices over any task
file, and --set still wins."""

from __future__ import annotations

from pathlib import Path

import pytest

from lapp_cli.prompts import template_path
from lapp_cli.spec.profiles import PROFILES, flat
from lapp_cli.validate import load_task
from tests.conftest import TASKS

pytestmark = pytest.mark.unit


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


def test_paper_profile_gives_the_papers_numbers_over_the_cpu_sized_plane() -> None:
    spec = load_task(TASKS / "plane.toml", ['task.profile="paper"'])
    pref, ppo = spec.preference, spec.ppo
    assert (pref.ensemble_size, pref.keep, pref.n_min, pref.n_max) == (9, 3, 30, 90)
    assert (pref.alpha, pref.epsilon, pref.dataset_size, pref.relabel_interval) == (1.3, 0.15, 500, 100)
    assert (pref.initial_pairs, pref.pairs_per_iteration) == (500, 1)
    assert (pref.layers, pref.embed_dim, pref.heads) == (6, 128, 8)
    assert (spec.prompt.segment_length, spec.prompt.pairs_per_prompt, spec.llm.samples) == (24, 5, 15)
    assert ppo.actor_hidden == [512, 256, 128] and ppo.clip_param == 0.2 and ppo.num_steps_per_env == 24
    assert spec.sim.policy_dt == pytest.approx(0.02)
    cpu = load_task(TASKS / "plane.toml")  # our defaults: sized for a 2-core CPU, each value says why
    assert (cpu.preference.ensemble_size, cpu.preference.layers, cpu.preference.relabel_interval) == (5, 2, 20)
    assert cpu.ppo.actor_hidden == [256, 128, 64] and cpu.reward["base_height_exp"].weight == 0.0
