"""Named tables (criteria, LLM/predictor state, observation terms), ``[eval.success]`` and the schema.

``data/task_lists_snapshot.json`` was written from the list-syntax task files before they became named
tables: every shipped task must give the consumers the same ordered lists (and the same everything else).
"""

from __future__ import annotations

import json
import math
import subprocess
import typing
from pathlib import Path

import pytest
from lapp_backends.robots import default_joint_angles, load_robot
from pydantic import BaseModel

from lapp_cli.evaluation import metrics as em
from lapp_cli.predictor.features import FeatureLayout
from lapp_cli.spec import SpecError, TaskSpec, dumps_toml, models
from lapp_cli.validate import load_task

from .conftest import LAPP, TASKS

SNAPSHOT = json.loads((Path(__file__).parent / "data" / "task_lists_snapshot.json").read_text())


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def problems(path: Path, overrides: list[str] | None = None) -> list[tuple[str | None, str | None, str]]:
    with pytest.raises(SpecError) as err:
        load_task(path, overrides)
    return [(p.file, p.key, p.message) for p in err.value.problems]


ADDED_LATER = {("task", "profile"): "lapp", ("prompt", "criteria"): "staged", ("prompt", "adaptive_template"): None,
               ("preference", "attention"): "banded", ("ppo", "scale_by_dt"): True,
               ("train", "init_from"): None,
               ("train", "init_critic"): False,
               ("train", "logger"): "tensorboard", ("train", "wandb_project"): "lapp",
               ("sim", "contact"): models.ContactSpec().model_dump(mode="json"),
               ("preference", "queries"): models.QuerySpec().model_dump(mode="json"), ("sim", "warp_device"): "auto",
               ("sim", "warp_graph"): True, ("preference", "reward_offset"): "fit",
               ("sim", "objects"): {}, ("sim", "parts"): {}}  # the scene of the manipulation tasks (issue 19)


# Deliberate default changes since the snapshot (issue 14: plane.toml, which every task extends, sized for a
# 2-core CPU): a task that inherited the old value now has the new one; a task that set its own keeps it.
CHANGED_DEFAULTS = {
    ("train",): {"torch_threads": (1, 2)},
    ("preference",): {"layers": (6, 2), "embed_dim": (128, 32), "heads": (8, 4), "n_min": (30, 10),
                      "n_max": (90, 30), "initial_pairs": (500, 300), "pairs_per_iteration": (1, 10),
                      "relabel_interval": (100, 20), "ensemble_size": (9, 5)},
    ("ppo",): {"actor_hidden": ([512, 256, 128], [256, 128, 64]), "critic_hidden": ([512, 256, 128], [256, 128, 64])},
    ("sim", "commands"): {"lin_vel_x": ([0.0, 2.2], [0.0, 1.5])},
    ("reward", "base_height_exp"): {"weight": (1.0, 0.0)},
}
# Issue 15: the backflip's Euler attitude terms, world-frame rates and Euler pitch progress, each swapped for
# the one that stays put through a flip (tests/test_flip_attitude.py).
FLIP_SAFE_TERMS = {"roll_sq": "flip_roll_sq", "yaw_sq": "flip_yaw_sq", "roll_rate_sq": "ang_vel_x",
                   "yaw_rate_sq": "ang_vel_z", "pitch_progress": "flip_progress"}
JUMP_FAMILY = ("jump", "backflip")
# Issue 14: the yaw-tracking weight of the plane reward (an alive bonus under forward-only commands), for the
# tasks that inherit that reward; a task with its own [reward] keeps its own.
YAW_WEIGHT = (0.5, 0.1)
PLANE_REWARD = ("plane", "bounding", "cadence_high", "cadence_low", "plane_transfer")
PLANE_DESCRIPTION = "Go2 locomotion on a flat plane, tracking a forward velocity command in [0, 1.5] m/s"
# Issue 41: each task's LLM budget cap covers its default schedule's bill at gpt-4o-mini prices (checked in
# tests/test_llm_preflight.py); the manipulation tasks' short schedules fit the old $5.
LLM_CAPS = {"plane": 10.0, "plane_transfer": 10.0, "jump": 10.0, "backflip": 30.0, "stairs": 30.0,
            "bounding": 25.0, "cadence_high": 25.0, "cadence_low": 25.0, "obstacles": 25.0, "slope": 25.0, "wave": 25.0}


def with_changed_defaults(rest: dict[str, typing.Any]) -> None:
    for path, changes in CHANGED_DEFAULTS.items():
        table = rest
        for part in path:
            table = table.get(part, {})
        for key, (old, new) in changes.items():
            if key in table and table[key] == old:
                table[key] = new


def joint_pose(overrides: dict[str, float]) -> dict[str, float]:
    """The Go2's joint angles a default_joint_pos table gives (groups or joints over the robot's own pose)."""
    return default_joint_angles(load_robot("go2"), overrides)


def consumer_view(spec: TaskSpec) -> dict[str, typing.Any]:
    """What the consumers read, in the snapshot's shape (tuples as lists, as JSON has them)."""
    rule = em.success_rule(spec)
    rest = json.loads(spec.model_dump_json())
    rest["task"].pop("replace"), rest["task"].pop("extends"), rest.pop("observation"), rest.pop("eval")
    assert rest["task"].pop("plugins") == []  # a field added after the snapshot; no shipped task uses it
    assert rest["sim"].pop("entities") == {}  # added later too: the legged family has no scene entities
    assert rest["sim"]["termination"].pop("min_object_height") is None  # added with the manipulation tasks
    for (section, key), default in ADDED_LATER.items():  # fields added after the snapshot, at their defaults
        assert rest[section].pop(key) == default, (section, key)
    # added later too, and made plane's default (issue 14); the jump family keeps its penalties whole
    assert rest["ppo"].pop("only_positive_env_reward") == (spec.task.name not in JUMP_FAMILY)
    rest["sim"]["init"]["default_joint_pos"] = joint_pose(rest["sim"]["init"]["default_joint_pos"])
    rest["teacher"].pop("criteria")
    for key in ("llm", "predictor", "predictor_components"):
        rest["state"].pop(key)
    return {
        "criteria": [[c.metric, c.weight, c.params, c.gate, c.gate_min, c.gate_params, c.gate_fallback]
                     for c in spec.teacher.criteria],
        "llm": [[v.name, v.decimals, v.label] for v in spec.state.llm],
        "predictor": list(spec.state.predictor),
        "features": [[e.name, None if e.components is None else list(e.components), e.scale]
                     for e in FeatureLayout.from_spec(spec.state, spec.observation).entries],
        "policy": [[t.name, t.scale, t.noise] for t in spec.observation.policy],
        "critic": None if spec.observation.critic is None else [[t.name, t.scale, t.noise]
                                                                for t in spec.observation.critic],
        "success": None if rule is None else {
            "description": rule.description, "no_termination": rule.no_termination,
            "conditions": [[c.metric, c.op, c.value, c.last_s, c.params] for c in rule.conditions]},
        "rest": rest,
    }


GAIT_ON_COMMAND = {"bounding": "sync_error", "cadence_high": "cadence", "cadence_low": "cadence"}


# --- behaviour unchanged --------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(SNAPSHOT))
def test_shipped_tasks_give_the_lists_of_the_old_files(name: str) -> None:
    old = json.loads(json.dumps(SNAPSHOT[name]))
    init = old["rest"]["sim"]["init"]  # the snapshot's pose is by the joint groups the spec then required
    init["default_joint_pos"] = joint_pose(init["default_joint_pos"])
    with_changed_defaults(old["rest"])
    old["rest"]["llm"]["max_cost_usd"] = LLM_CAPS.get(name, old["rest"]["llm"]["max_cost_usd"])
    if name in PLANE_REWARD:
        assert old["rest"]["reward"]["tracking_ang_vel"]["weight"] == YAW_WEIGHT[0]
        old["rest"]["reward"]["tracking_ang_vel"]["weight"] = YAW_WEIGHT[1]
    if name == "plane":
        old["rest"]["task"]["description"] = PLANE_DESCRIPTION
    view = consumer_view(load_task(TASKS / f"{name}.toml"))
    if name in GAIT_ON_COMMAND:  # on purpose since: the gait is judged on command, as the prompts stage it
        view["criteria"] = [[c[0], c[1], c[2], "upright", 0.9, *c[5:]] if c[0] == GAIT_ON_COMMAND[name] else c
                            for c in view["criteria"]]
    if name == "backflip":  # shown to the LLM on purpose since: the pitch counted through full turns
        view["llm"] = [v for v in view["llm"] if v[0] != "base_pitch_unwrapped"]
        reward = old["rest"]["reward"]  # on purpose since (issue 15): the same weights on terms a flip can't trip
        for was, now in FLIP_SAFE_TERMS.items():
            reward[now] = reward.pop(was)
        # on purpose since (issue 15): rotation paid up to one turn, and the landing after it
        reward["flip_landed"] = {"weight": 1.0}
        reward["flip_overturn"] = {"weight": -20.0}  # and, since the capped runs tumbled, the turn past it costs
        for term in ("pitch_rate", "gravity_rotation"):  # the paper's spin terms too, from the review after
            reward[term]["max_turn"] = 2 * math.pi
        view["predictor"] = [v for v in view["predictor"] if v != "base_pitch_unwrapped"]
        view["features"] = [f for f in view["features"] if f[0] != "base_pitch_unwrapped"]
        view["criteria"] = [[c[0], c[1], {}, *c[3:]] if c[0] == "backflip_rotation" else c
                            for c in view["criteria"] if c[0] not in ("flip_landed", "flip_overturn")]
    assert view == old


def test_shipped_variants_use_no_old_lists_and_no_wide_replace() -> None:
    for path in TASKS.glob("*.toml"):
        text = path.read_text()
        assert "[[" not in text and "llm = [" not in text and "predictor = [" not in text, path.name
    jump = load_task(TASKS / "jump.toml")
    assert jump.task.replace == ["reward", "teacher.criteria"]


@pytest.mark.parametrize("name", sorted(SNAPSHOT))
def test_resolved_spec_reloads_to_the_same_spec(name: str, task_dir: Path) -> None:
    spec = load_task(task_dir / f"{name}.toml")
    again = load_task(write(task_dir / "resolved.toml", dumps_toml(spec)))
    assert again.model_dump(exclude={"task"}) == spec.model_dump(exclude={"task"})
    assert again.task.name == spec.task.name
    assert dumps_toml(again) == dumps_toml(spec)


def test_python_lists_still_validate() -> None:  # presets and tests build specs from lists
    spec = load_task(TASKS / "bounding.toml")
    assert TaskSpec.model_validate(spec.model_dump()) == spec
    teacher = models.TeacherSpec(criteria=[models.CriterionSpec(metric="upright", weight=1.0),
                                           models.CriterionSpec(metric="foot_slip", weight=0.0)])
    assert [c.name for c in teacher.criteria] == ["upright"]  # weight 0 drops it here too
    with pytest.raises(ValueError, match="more than one entry named 'command'"):
        models.StateSpec(predictor=["command", "command"])


# --- deltas ---------------------------------------------------------------------------------------------

def test_a_variant_changes_adds_and_drops_single_entries(task_dir: Path) -> None:
    path = write(task_dir / "v.toml", '[task]\nname = "v"\nextends = "plane.toml"\n'
                 '[teacher.criteria]\nupright.weight = 5.0\nattitude_error.weight = 0\n'
                 'foot_slip.enabled = false\nsync_error = { weight = -1.0, order = 15 }\n'
                 '[state.llm]\nbase_rpy.decimals = 3\nfeet_heights = { decimals = 3, order = 5 }\n'
                 '[observation.policy]\njoint_vel.noise = 1.5\nbase_height = { order = 35 }\n')
    spec = load_task(path)
    assert [(c.name, c.weight) for c in spec.teacher.criteria] == [
        ("upright", 5.0), ("sync_error", -1.0), ("height_error", -2.0), ("velocity_error", -1.5)]
    assert [(v.name, v.decimals) for v in spec.state.llm] == [
        ("feet_heights", 3), ("command", 1), ("base_lin_vel", 2), ("base_ang_vel", 2), ("base_height", 2),
        ("base_rpy", 3), ("feet_contacts", 0)]
    policy = [(t.name, t.scale, t.noise) for t in spec.observation.policy]
    assert policy[3] == ("base_height", 1.0, 0.0) and ("joint_vel", 0.05, 1.5) in policy
    found = problems(path, ["state.llm.base_rpy.enabled=false"])  # the template still asks for it
    assert len(found) == 1 and "names 'base_rpy', which is not in [state].llm" in found[0][2]
    over = load_task(TASKS / "plane.toml", ["teacher.criteria.foot_slip.weight=0",
                                            "state.predictor.command.enabled=false"])
    assert "foot_slip" not in [c.name for c in over.teacher.criteria] and "command" not in over.state.predictor


def test_backflip_success_rule_is_the_task_files(task_dir: Path) -> None:
    flip = load_task(TASKS / "backflip.toml")
    rule = em.success_rule(flip)
    assert rule is not None and [(c.metric, c.op, c.value, c.last_s) for c in rule.conditions] == [
        ("backflip_rotation", ">=", 330.0, None), ("base_contact_rate", "<=", 0.0, None), ("upright", ">=", 1.0, 0.5)]
    assert em.success_rule(load_task(TASKS / "jump.toml")) is None
    variant = write(task_dir / "v.toml", '[task]\nname = "flip2"\nextends = "backflip.toml"\n'
                    '[eval.success.conditions]\nrotation.min = 300.0\nlanded_upright.enabled = false\n')
    rule = em.success_rule(load_task(variant))
    assert rule is not None and [(c.metric, c.value) for c in rule.conditions] == [
        ("backflip_rotation", 300.0), ("base_contact_rate", 0.0)]
    bad = write(task_dir / "b.toml", '[task]\nname = "b"\nextends = "plane.toml"\n'
                '[eval.success.conditions]\nfoo = { metric = "upright" }\nbar = { metric = "uprigt", min = 1 }\n')
    found = {key: msg for _, key, msg in problems(bad)}
    assert "give min, max or both" in found["eval.success.conditions.foo"]


# --- errors ---------------------------------------------------------------------------------------------

def test_old_list_syntax_is_one_migration_line_per_section(task_dir: Path) -> None:
    path = write(task_dir / "old.toml", '[task]\nname = "old"\nextends = "plane.toml"\n'
                 '[state]\nllm = [{ name = "command", decimals = 1 }]\npredictor = ["command"]\n'
                 '[[teacher.criteria]]\nmetric = "upright"\nweight = 1.0\n'
                 '[[observation.critic]]\nname = "command"\n')
    found = problems(path, ["observation.policy=[]"])
    assert [(f, k) for f, k, _ in found] == [(str(path), "teacher.criteria"), (str(path), "state.llm"),
                                             (str(path), "state.predictor"), ("--set", "observation.policy"),
                                             (str(path), "observation.critic")]
    for _, key, message in found:
        assert message.startswith(f"a list is the old syntax; write [{key}.NAME] tables, e.g. [{key}")
    out = subprocess.run([LAPP, "tasks", "validate", str(path)], capture_output=True, text=True)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 4 and "Traceback" not in out.stderr


def test_entry_problems_name_the_entry(task_dir: Path) -> None:
    path = write(task_dir / "bad.toml", '[task]\nname = "bad"\nextends = "plane.toml"\n'
                 '[state.llm]\nfeet_heights = { decimals = 2 }\ncommand = { decimals = 9, ordr = 3 }\n'
                 'base_height = { order = 20 }\nbase_rpy = { order = "x", name = "z" }\n'
                 '[state.predictor]\nfeet_contacts = { order = 70, components = [1] }\n'
                 '[teacher.criteria]\nfoo = 3\nupright = { weight = "x" }\nbar = { enabled = 1 }\n')
    found = {key: (file, msg) for file, key, msg in problems(path)}
    assert found["state.llm.feet_heights.order"][1].startswith("required key is missing")
    assert found["state.llm.base_height.order"] == (str(path), "order 20 is also that of 'base_lin_vel'; "
                                                    "orders must be unique in the section")
    assert "expected an integer" in found["state.llm.base_rpy.order"][1]
    assert "the table key ('base_rpy') is the state variable" in found["state.llm.base_rpy.name"][1]
    assert "less than or equal to 6" in found["state.llm.command.decimals"][1]
    assert "did you mean 'order'" in found["state.llm.command.ordr"][1]
    assert "takes only order and enabled" in found["state.predictor.feet_contacts.components"][1]
    assert found["teacher.criteria.foo"][1].startswith("expected a table")
    assert "valid number" in found["teacher.criteria.upright.weight"][1]
    assert "true or false" in found["teacher.criteria.bar.enabled"][1]
    assert len([k for k in found if k == "teacher.criteria.foo"]) == 1


# --- descriptions and the schema ------------------------------------------------------------------------

def all_models(model: type[BaseModel] = TaskSpec, seen: set[type] | None = None) -> set[type[BaseModel]]:
    seen = set() if seen is None else seen
    seen.add(model)
    for info in model.model_fields.values():
        for inner in models._models_in(info.annotation):
            if inner not in seen:
                all_models(inner, seen)
    return seen


def test_every_field_has_a_description() -> None:
    found = all_models()
    assert {models.CriterionSpec, models.ObsTerm, models.LlmVar, models.SuccessCondition} <= found
    missing = [f"{m.__name__}.{name}" for m in found for name, info in m.model_fields.items()
               if not (info.description or "").strip()]
    assert missing == []
    assert all(text.strip() for text in models.TABLE_KEYS.values())
    rows = models.schema_rows()
    assert all(row[3] for row in rows) and len({row[0] for row in rows}) == len(rows)
    keys = {row[0] for row in rows}
    assert {"teacher.criteria.NAME.weight", "teacher.criteria.NAME.order", "state.predictor.NAME.enabled",
            "observation.policy.NAME.scale", "eval.success.conditions.NAME.min", "reward.NAME.weight"} <= keys


def test_tasks_schema_prints_plain_text() -> None:
    out = subprocess.run([LAPP, "tasks", "schema", "teacher.criteria"], capture_output=True, text=True,
                         env={"COLUMNS": "200", "PATH": ""})
    assert out.returncode == 0, out.stderr
    assert "teacher.criteria.NAME.gate_fallback" in out.stdout and "sim.dt" not in out.stdout
    assert "[teacher.criteria.NAME] tables" in out.stdout  # brackets shown, not taken as rich markup
    bad = subprocess.run([LAPP, "tasks", "schema", "nope"], capture_output=True, text=True)
    assert bad.returncode == 2 and "sections: eval, llm" in bad.stderr
