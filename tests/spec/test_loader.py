"""Task-spec loading: defaults, extends, --set overrides, named tables, and every error class, each reported
against the file that holds the key, never a traceback (a seeded fuzz of the shipped tasks included).

``data/task_lists_snapshot.json`` was written from the list-syntax task files before they became named
tables: every shipped task must give the consumers the same ordered lists (and the same everything else).
"""

from __future__ import annotations

import json
import math
import os
import random
import re
import subprocess
import time
import typing
from pathlib import Path

import pytest
from lapp_backends.robots import default_joint_angles, load_robot

from lapp_cli.evaluation import metrics as em
from lapp_cli.predictor.features import FeatureLayout
from lapp_cli.spec import SpecError, TaskSpec, dumps_toml, models
from lapp_cli.spec.loader import parse_override
from lapp_cli.validate import load_task
from tests.conftest import DATA, LAPP, TASKS, legged_task_files
from tests.conftest import run_lapp as lapp
from tests.conftest import write_file as write

SNAPSHOT = json.loads((DATA / "task_lists_snapshot.json").read_text())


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
# the one that stays put through a flip (tests/rewards/test_terms.py).
FLIP_SAFE_TERMS = {"roll_sq": "flip_roll_sq", "yaw_sq": "flip_yaw_sq", "roll_rate_sq": "ang_vel_x",
                   "yaw_rate_sq": "ang_vel_z", "pitch_progress": "flip_progress"}
JUMP_FAMILY = ("jump", "backflip")
# Issue 14: the yaw-tracking weight of the plane reward (an alive bonus under forward-only commands), for the
# tasks that inherit that reward; a task with its own [reward] keeps its own.
YAW_WEIGHT = (0.5, 0.1)
PLANE_REWARD = ("plane", "bounding", "cadence_high", "cadence_low", "plane_transfer")
PLANE_DESCRIPTION = "Go2 locomotion on a flat plane, tracking a forward velocity command in [0, 1.5] m/s"
# Issue 41: each task's LLM budget cap covers its default schedule's bill at gpt-4o-mini prices (checked in
# tests/e2e/test_llm_preflight.py); the manipulation tasks' short schedules fit the old $5.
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


@pytest.mark.unit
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


@pytest.mark.unit
def test_shipped_variants_use_no_old_lists_and_no_wide_replace() -> None:
    for path in TASKS.glob("*.toml"):
        text = path.read_text()
        assert "[[" not in text and "llm = [" not in text and "predictor = [" not in text, path.name
    jump = load_task(TASKS / "jump.toml")
    assert jump.task.replace == ["reward", "teacher.criteria"]


@pytest.mark.unit
@pytest.mark.parametrize("name", sorted(SNAPSHOT))
def test_resolved_spec_reloads_to_the_same_spec(name: str, task_dir: Path) -> None:
    spec = load_task(task_dir / f"{name}.toml")
    again = load_task(write(task_dir / "resolved.toml", dumps_toml(spec)))
    assert again.model_dump(exclude={"task"}) == spec.model_dump(exclude={"task"})
    assert again.task.name == spec.task.name
    assert dumps_toml(again) == dumps_toml(spec)


# --- deltas ---------------------------------------------------------------------------------------------


@pytest.mark.unit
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


@pytest.mark.unit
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


@pytest.mark.e2e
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


@pytest.mark.unit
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


@pytest.mark.unit
def test_every_shipped_task_validates() -> None:
    names = set()
    for path in sorted(TASKS.glob("*.toml")):
        spec = load_task(path)
        names.add(spec.task.name)
        assert spec.reward, f"{path.name} has no reward terms"
    assert {"plane", "stairs", "obstacles", "slope", "wave", "bounding", "cadence_high", "cadence_low",
            "jump", "backflip"} <= names


@pytest.mark.unit
def test_extends_deep_merges_child_wins() -> None:
    plane, bounding = load_task(TASKS / "plane.toml"), load_task(TASKS / "bounding.toml")
    assert bounding.task.name == "bounding"
    assert bounding.prompt.template == "prompts/bounding.md"
    assert bounding.prompt.segment_length == plane.prompt.segment_length  # inherited
    assert bounding.reward.keys() == plane.reward.keys()
    assert any(c.metric == "sync_error" for c in bounding.teacher.criteria)
    cadence = load_task(TASKS / "cadence_high.toml")
    assert cadence.preference.seq_len == 8 and cadence.preference.embed_dim == 32  # own, inherited


@pytest.mark.unit
def test_replace_drops_the_parents_table() -> None:
    stairs = load_task(TASKS / "stairs.toml")
    assert "base_height_exp" not in stairs.reward and "stumble" in stairs.reward
    assert stairs.sim.terrain.type == "stairs"


@pytest.mark.unit
def test_extends_cycle_is_an_error(tmp_path: Path) -> None:
    write(tmp_path / "a.toml", '[task]\nname = "a"\nextends = "b.toml"\n')
    write(tmp_path / "b.toml", '[task]\nname = "b"\nextends = "a.toml"\n')
    with pytest.raises(SpecError, match="cycle in extends: a.toml -> b.toml -> a.toml") as err:
        load_task(tmp_path / "a.toml")
    assert err.value.key == "task.extends"


@pytest.mark.unit
def test_missing_extended_file(tmp_path: Path) -> None:
    write(tmp_path / "a.toml", '[task]\nname = "a"\nextends = "nowhere.toml"\n')
    with pytest.raises(SpecError, match="'nowhere.toml' not found"):
        load_task(tmp_path / "a.toml")


@pytest.mark.unit
def test_unknown_key_suggests_the_close_one(task_dir: Path) -> None:
    path = write(task_dir / "typo.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[sim]\nnum_env = 4\n')
    with pytest.raises(SpecError) as err:
        load_task(path)
    assert err.value.key == "sim.num_env"
    assert "did you mean 'num_envs'" in err.value.message
    assert err.value.file == str(path)


@pytest.mark.unit
def test_nested_unknown_key(task_dir: Path) -> None:
    path = write(task_dir / "typo.toml", '[task]\nname = "t"\nextends = "plane.toml"\n'
                 '[sim.solver]\niteration = 4\n')
    with pytest.raises(SpecError, match="did you mean 'iterations'") as err:
        load_task(path)
    assert err.value.key == "sim.solver.iteration"


@pytest.mark.unit
def test_wrong_type_and_out_of_range(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[preference]\nbeta = "x"\n')
    with pytest.raises(SpecError) as err:
        load_task(path)
    assert err.value.key == "preference.beta" and "valid number" in err.value.message
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[preference]\nkeep = 12\n')
    with pytest.raises(SpecError, match=r"keep \(12\) must not exceed ensemble_size \(5\)"):
        load_task(path)
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[sim]\nnum_envs = 0\n')
    with pytest.raises(SpecError, match="greater than or equal to 1") as err:
        load_task(path)
    assert err.value.key == "sim.num_envs"


@pytest.mark.unit
def test_toml_syntax_error_has_line_and_column(tmp_path: Path) -> None:
    path = write(tmp_path / "t.toml", '[task]\nname = "t"\n[sim\n')
    with pytest.raises(SpecError, match=r"line 3, column 5"):
        load_task(path)


@pytest.mark.unit
def test_missing_file_and_missing_template(task_dir: Path) -> None:
    with pytest.raises(SpecError, match="file not found"):
        load_task(task_dir / "absent.toml")
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[prompt]\n'
                 'template = "prompts/absent.md"\n')
    with pytest.raises(SpecError, match="template file 'prompts/absent.md' not found") as err:
        load_task(path)
    assert err.value.key == "prompt.template"


@pytest.mark.unit
def test_unknown_names_are_spec_errors(task_dir: Path) -> None:
    cases = {
        '[reward]\ntracking_lin_vell = { weight = 1.0 }\n': ("reward.tracking_lin_vell", "tracking_lin_vel"),
        '[reward]\ntracking_lin_vel = { weight = 1.0, sigmaa = 0.2 }\n': ("reward.tracking_lin_vel", "sigma"),
        '[state.predictor]\nbase_lin_vell = { order = 70 }\n': ("state.predictor.base_lin_vell", "base_lin_vel"),
        '[sim]\nbackend = "mujocoo"\n': ("sim.backend", "mujoco"),
        '[teacher.criteria]\nsync = { metric = "sync_eror", weight = 1.0, order = 60 }\n': (
            "teacher.criteria.sync.metric", "sync_error"),
    }
    for body, (key, suggestion) in cases.items():
        path = write(task_dir / "t.toml", f'[task]\nname = "t"\nextends = "plane.toml"\n{body}')
        with pytest.raises(SpecError) as err:
            load_task(path)
        assert err.value.key == key, body
        assert suggestion in err.value.message, body


@pytest.mark.unit
def test_set_overrides_are_validated() -> None:
    spec = load_task(TASKS / "plane.toml", ["sim.num_envs=16", "preference.predictor=mlp",
                                            "ppo.actor_hidden=[64, 64]", "llm.labeller=openai/gpt-4o-mini"])
    assert spec.sim.num_envs == 16 and spec.preference.predictor == "mlp"
    assert spec.ppo.actor_hidden == [64, 64] and spec.llm.labeller == "openai/gpt-4o-mini"
    with pytest.raises(SpecError) as err:
        load_task(TASKS / "plane.toml", ["sim.num_envs=-1"])
    assert err.value.file == "--set" and err.value.key == "sim.num_envs"
    with pytest.raises(SpecError, match="did you mean 'num_envs'"):
        load_task(TASKS / "plane.toml", ["sim.num_env=4"])
    with pytest.raises(SpecError, match="expected KEY=VALUE"):
        parse_override("sim.num_envs")


@pytest.mark.unit
def test_pybullet_support_is_checked_at_validation() -> None:
    legged = legged_task_files()
    for path in sorted(TASKS.glob("*.toml")):
        if path in legged:
            assert load_task(path, ["sim.backend=pybullet"]).sim.backend == "pybullet"
        else:  # the Shadow Hands
            with pytest.raises(SpecError, match="runs on mujoco"):
                load_task(path, ["sim.backend=pybullet"])
    assert len(legged) == len(list(TASKS.glob("*.toml"))) - 3
    with pytest.raises(SpecError, match="not supported on pybullet") as err:
        load_task(TASKS / "plane.toml", ["sim.backend=pybullet", "sim.robot=menagerie:unitree_go2"])
    assert err.value.key == "sim.robot"


# --- several problems -----------------------------------------------------------------------------------


@pytest.mark.e2e
def test_every_validation_problem_is_reported_with_its_key(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[sim]\nnum_envs = 0\nnum_env = 4\n'
                 '[preference]\nbeta = "x"\n[ppo]\nactivation = "swish"\n')
    found = problems(path)
    keys = [key for _, key, _ in found]
    assert keys == ["sim.num_envs", "sim.num_env", "preference.beta", "ppo.activation"], found
    messages = dict((key, msg) for _, key, msg in found)
    assert "(got 0)" in messages["sim.num_envs"] and "did you mean 'num_envs'" in messages["sim.num_env"]
    assert all(file == str(path) for file, _, _ in found)
    out = lapp("tasks", "validate", str(path))
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 4 and "more problem" not in out.stderr
    assert all(line.startswith(f"error: {path}: ") for line in lines) and "Traceback" not in out.stderr


@pytest.mark.unit
def test_every_name_problem_is_reported(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n'
                 '[reward]\ntracking_lin_vell = { weight = 1.0 }\n'
                 '[state.predictor]\nbase_lin_vell = { order = 70 }\nfeet_contact = { order = 80 }\n'
                 '[teacher.criteria]\nsync = { metric = "sync_eror", weight = 1.0, order = 60 }\n')
    found = {key: msg for _, key, msg in problems(path)}
    assert set(found) == {"reward.tracking_lin_vell", "state.predictor.base_lin_vell",
                          "state.predictor.feet_contact", "teacher.criteria.sync.metric"}, found
    assert "did you mean 'tracking_lin_vel'" in found["reward.tracking_lin_vell"]
    assert "did you mean 'feet_contacts'" in found["state.predictor.feet_contact"]


@pytest.mark.unit
def test_bad_overrides_are_reported_with_the_files_problems(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[preference]\nbeta = "x"\n')
    found = problems(path, ["sim.num_envs=zero", "nokeyvalue", "ppo.lam=2"])
    assert [(f, k) for f, k, _ in found] == [("--set", "nokeyvalue"), ("--set", "sim.num_envs"),
                                             (str(path), "preference.beta"), ("--set", "ppo.lam")]


# --- the file that holds the key ------------------------------------------------------------------------


@pytest.mark.e2e
def test_errors_name_the_file_that_holds_the_key(task_dir: Path) -> None:
    parent = write(task_dir / "parent.toml", '[task]\nname = "parent"\nextends = "plane.toml"\n'
                   '[sim]\nnum_envs = 0\n[sim.solver]\niteration = 4\n[state.llm.command]\ndecimals = "x"\n')
    child = write(task_dir / "child.toml", '[task]\nname = "child"\nextends = "parent.toml"\n'
                  '[sim]\ndt = -1\n[preference]\nbeta = "x"\n')
    plane = write(task_dir / "plane.toml", (TASKS / "plane.toml").read_text().replace(
        "num_envs = ", "num_envs = 4\nbogus_key = 1\n# num_envs = ", 1))
    found = {key: file for file, key, _ in problems(child, ["ppo.lam=2"])}
    assert found == {"sim.num_envs": str(parent), "sim.solver.iteration": str(parent),
                     "state.llm.command.decimals": str(parent),  # the file holding the entry's key
                     "sim.dt": str(child), "preference.beta": str(child),
                     "sim.bogus_key": str(plane),  # the grandparent
                     "ppo.lam": "--set"}
    out = lapp("tasks", "validate", str(child))
    assert out.returncode == 2 and f"error: {parent}: sim.num_envs: " in out.stderr
    assert f"error: {plane}: sim.bogus_key: unknown key" in out.stderr


@pytest.mark.unit
def test_name_errors_in_a_parent_name_the_parent(task_dir: Path) -> None:
    parent = write(task_dir / "parent.toml", '[task]\nname = "parent"\nextends = "plane.toml"\n'
                   '[reward]\ntracking_lin_vell = { weight = 1.0 }\n')
    child = write(task_dir / "child.toml", '[task]\nname = "child"\nextends = "parent.toml"\n'
                  '[teacher.criteria.sync]\nmetric = "sync_eror"\nweight = 1.0\norder = 60\n')
    found = {key: file for file, key, _ in problems(child)}
    assert found == {"reward.tracking_lin_vell": str(parent), "teacher.criteria.sync.metric": str(child)}


@pytest.mark.unit
def test_a_replaced_table_belongs_to_the_file_that_replaced_it(task_dir: Path) -> None:
    child = write(task_dir / "child.toml", '[task]\nname = "c"\nextends = "plane.toml"\nreplace = ["reward"]\n'
                  '[reward]\ntracking_lin_vel = { weight = "heavy" }\n')
    assert problems(child)[0][:2] == (str(child), "reward.tracking_lin_vel.weight")


# --- files that are not task files ----------------------------------------------------------------------


@pytest.mark.e2e
@pytest.mark.parametrize(("content", "byte"), [
    (b"\xff\xfe[\x00t\x00", 0xFF),  # UTF-16
    ('[task]\nname = "t"\ndescription = "café"\n'.encode("latin-1"), 0xE9),
])
def test_non_utf8_task_file_is_one_line(tmp_path: Path, content: bytes, byte: int) -> None:
    path = write(tmp_path / "t.toml", content)
    offset = content.index(bytes([byte]))
    [(file, key, message)] = problems(path)
    assert file == str(path) and key is None
    assert message.startswith(f"not UTF-8 text (byte 0x{byte:02x} at offset {offset})")
    out = lapp("tasks", "validate", str(path))
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
    assert f"error: {path}: not UTF-8 text" in out.stderr


@pytest.mark.unit
def test_non_utf8_parent_and_template_are_named(task_dir: Path) -> None:
    write(task_dir / "parent.toml", b'[task]\nname = "p\xe9"\n')
    child = write(task_dir / "child.toml", '[task]\nname = "c"\nextends = "parent.toml"\n')
    assert problems(child)[0][0] == str(task_dir / "parent.toml")
    write(task_dir.parent / "prompts" / "bad.md", b"{{variables}}\n\xff\n")
    task = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[prompt]\n'
                 'template = "prompts/bad.md"\n')
    [(file, _, message)] = problems(task)
    assert file == str(task_dir.parent / "prompts" / "bad.md") and message.startswith("not UTF-8 text (byte 0xff")


@pytest.mark.unit
def test_a_utf8_bom_is_accepted(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", "\ufeff" + (TASKS / "plane.toml").read_text())
    assert load_task(path).task.name == "plane"


@pytest.mark.e2e
def test_a_folder_or_unreadable_file_is_one_line(tmp_path: Path) -> None:
    folder = tmp_path / "dir.toml"
    folder.mkdir()
    assert problems(folder) == [(str(folder), None, "is a folder; expected a task file (TOML)")]
    out = lapp("tasks", "show", str(tmp_path))
    assert out.returncode == 2 and "is a folder" in out.stderr and "Traceback" not in out.stderr
    if os.geteuid() != 0:  # root reads anything
        locked = write(tmp_path / "locked.toml", '[task]\nname = "t"\n')
        locked.chmod(0)
        assert problems(locked) == [(str(locked), None, "cannot read: permission denied")]


# --- the LLM provider -----------------------------------------------------------------------------------


@pytest.mark.e2e
def test_unknown_provider_is_rejected_offline(task_dir: Path) -> None:
    [(file, key, message)] = problems(TASKS / "plane.toml", ["llm.labeller=nosuchprovider/x"])
    assert (file, key) == ("--set", "llm.labeller") and "PROVIDER/MODEL" in message
    [(_, _, message)] = problems(TASKS / "plane.toml", ["llm.labeller=opnai/gpt-4o-mini"])
    assert "did you mean 'openai'" in message
    # An unprefixed name on a custom server fails in litellm too: say how to write it (or name the provider).
    base = ["llm.api_base=http://127.0.0.1:9/v1"]
    [(_, key, message)] = problems(TASKS / "plane.toml", [*base, "llm.labeller=my-local-model"])
    assert key == "llm.labeller" and "openai/MODEL" in message
    for model, more in (("openai/gpt-4o-mini", []), ("anthropic/claude-3-5-haiku-latest", []),
                        ("ollama/llama3.1", []), ("gpt-4o-mini", []), ("replay:labels.npz", []),
                        ("openai/my-local-model", base),
                        ("my-local-model", [*base, "llm.extra={custom_llm_provider = 'openai'}"])):
        assert load_task(TASKS / "plane.toml", [f"llm.labeller={model}", *more]).llm.labeller == model
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[llm]\nlabeller = "nosuch/x"\n')
    out = lapp("tasks", "validate", str(path))
    assert out.returncode == 2 and f"error: {path}: llm.labeller: litellm cannot tell" in out.stderr


# --- fuzz -----------------------------------------------------------------------------------------------


JUNK = ["", "0", "-1", "1e400", "nan", "inf", "true", '"x"', "[]", "[1, 2]", "{}", '{a = 1}', "1979-05-27",
        '"\u00e9\u4e2d\U0001f600"', '"' + "a" * 300 + '"', "[[1], [2]]", '"{{var:nope}}"', "-0.0",
        "99999999999999999999"]


SET_KEYS = ["sim.num_envs", "sim", "sim.terrain.type", "reward.feet_air_time.weight", "prompt.template", "state.llm",
            "teacher.criteria", "llm.extra", "llm.api_base", "task.name", "a.b.c", "preference", ".x", "x..y", ""]


def mutate(text: str, rng: random.Random) -> bytes:
    """One random edit of a task file: bytes deleted, duplicated or replaced, lines dropped or repeated,
    values swapped for other types, random unicode."""
    data = bytearray(text.encode())
    lines = text.splitlines(keepends=True)
    kind = rng.randrange(7)
    if kind == 0 and data:
        i = rng.randrange(len(data))
        del data[i:i + rng.randint(1, 8)]
    elif kind == 1 and data:
        i = rng.randrange(len(data))
        data[i:i] = data[i:i + rng.randint(1, 16)]
    elif kind == 2 and data:
        for _ in range(rng.randint(1, 4)):
            data[rng.randrange(len(data))] = rng.randrange(256)
    elif kind == 3 and lines:
        del lines[rng.randrange(len(lines))]
        data = bytearray("".join(lines).encode())
    elif kind == 4 and lines:
        i = rng.randrange(len(lines))
        lines.insert(rng.randrange(len(lines)), lines[i])
        data = bytearray("".join(lines).encode())
    elif kind == 5:
        values = [m for m in re.finditer(r"(?m)^(\s*[\w.]+\s*=\s*)(.+)$", text)]
        if values:
            m = rng.choice(values)
            data = bytearray((text[:m.start(2)] + rng.choice(JUNK) + text[m.end(2):]).encode())
    else:
        i = rng.randrange(len(text) + 1)
        junk = "".join(chr(rng.choice([rng.randrange(32, 127), rng.randrange(0x80, 0x2FFF),
                                       rng.randrange(0x1F300, 0x1F6FF)])) for _ in range(rng.randint(1, 6)))
        data = bytearray((text[:i] + junk + text[i:]).encode())
    return bytes(data)


@pytest.mark.e2e
def test_fuzzed_task_files_give_a_spec_or_a_spec_error(task_dir: Path) -> None:
    rng = random.Random(20240611)
    sources = sorted(task_dir.glob("*.toml"))
    texts = {p.name: p.read_text() for p in sources}
    outcomes = {"ok": 0, "error": 0}
    end = time.monotonic() + 6.0
    samples: list[Path] = []
    case = 0
    while time.monotonic() < end and case < 400:
        name = rng.choice(sorted(texts))
        text = texts[name]
        content = mutate(text, rng)
        for _ in range(rng.randrange(3)):  # sometimes several edits on top of each other
            content = mutate(content.decode("utf-8", "replace"), rng)
        # A mutated parent is read by its children: write the fuzzed file under its own name sometimes.
        path = task_dir / (name if rng.random() < 0.2 else f"fuzz_{case}.toml")
        path.write_bytes(content)
        overrides = [f"{rng.choice(SET_KEYS)}={rng.choice(JUNK)}" for _ in range(rng.choice([0, 0, 0, 1, 2]))]
        try:
            load_task(path, overrides)
        except SpecError as exc:
            assert exc.lines() and all(line.strip() and "\n" not in line for line in exc.lines())
            outcomes["error"] += 1
            if len(samples) < 6 and rng.random() < 0.3:
                samples.append(path.rename(task_dir / f"sample_{case}.toml"))
        else:
            outcomes["ok"] += 1
        if path.name == name:
            path.write_text(text)  # restore the shipped file for the next case
        case += 1
    assert case >= 50 and outcomes["error"] >= 10 and outcomes["ok"] >= 1, (case, outcomes)
    out = subprocess.run([LAPP, "tasks", "validate", *map(str, samples)], capture_output=True, text=True,
                         timeout=120, cwd=task_dir.parent)
    assert out.returncode in (0, 2) and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert out.stderr.count("error: ") >= len(samples) > 0
