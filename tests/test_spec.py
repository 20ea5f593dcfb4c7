"""Task-spec parsing: defaults, extends, --set overrides and every error class."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from lapp_cli.spec import SpecError, resolved_dict
from lapp_cli.spec.loader import dumps_toml, parse_override
from lapp_cli.spec.secrets import check_sendable
from lapp_cli.validate import load_task

from .conftest import LAPP, TASKS, legged_task_files


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_every_shipped_task_validates() -> None:
    names = set()
    for path in sorted(TASKS.glob("*.toml")):
        spec = load_task(path)
        names.add(spec.task.name)
        assert spec.reward, f"{path.name} has no reward terms"
    assert {"plane", "stairs", "obstacles", "slope", "wave", "bounding", "cadence_high", "cadence_low",
            "jump", "backflip"} <= names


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


def test_extends_deep_merges_child_wins() -> None:
    plane, bounding = load_task(TASKS / "plane.toml"), load_task(TASKS / "bounding.toml")
    assert bounding.task.name == "bounding"
    assert bounding.prompt.template == "prompts/bounding.md"
    assert bounding.prompt.segment_length == plane.prompt.segment_length  # inherited
    assert bounding.reward.keys() == plane.reward.keys()
    assert any(c.metric == "sync_error" for c in bounding.teacher.criteria)
    cadence = load_task(TASKS / "cadence_high.toml")
    assert cadence.preference.seq_len == 8 and cadence.preference.embed_dim == 32  # own, inherited


def test_replace_drops_the_parents_table() -> None:
    stairs = load_task(TASKS / "stairs.toml")
    assert "base_height_exp" not in stairs.reward and "stumble" in stairs.reward
    assert stairs.sim.terrain.type == "stairs"


def test_extends_cycle_is_an_error(tmp_path: Path) -> None:
    write(tmp_path / "a.toml", '[task]\nname = "a"\nextends = "b.toml"\n')
    write(tmp_path / "b.toml", '[task]\nname = "b"\nextends = "a.toml"\n')
    with pytest.raises(SpecError, match="cycle in extends: a.toml -> b.toml -> a.toml") as err:
        load_task(tmp_path / "a.toml")
    assert err.value.key == "task.extends"


def test_missing_extended_file(tmp_path: Path) -> None:
    write(tmp_path / "a.toml", '[task]\nname = "a"\nextends = "nowhere.toml"\n')
    with pytest.raises(SpecError, match="'nowhere.toml' not found"):
        load_task(tmp_path / "a.toml")


def test_unknown_key_suggests_the_close_one(task_dir: Path) -> None:
    path = write(task_dir / "typo.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[sim]\nnum_env = 4\n')
    with pytest.raises(SpecError) as err:
        load_task(path)
    assert err.value.key == "sim.num_env"
    assert "did you mean 'num_envs'" in err.value.message
    assert err.value.file == str(path)


def test_nested_unknown_key(task_dir: Path) -> None:
    path = write(task_dir / "typo.toml", '[task]\nname = "t"\nextends = "plane.toml"\n'
                 '[sim.solver]\niteration = 4\n')
    with pytest.raises(SpecError, match="did you mean 'iterations'") as err:
        load_task(path)
    assert err.value.key == "sim.solver.iteration"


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


def test_toml_syntax_error_has_line_and_column(tmp_path: Path) -> None:
    path = write(tmp_path / "t.toml", '[task]\nname = "t"\n[sim\n')
    with pytest.raises(SpecError, match=r"line 3, column 5"):
        load_task(path)


def test_missing_file_and_missing_template(task_dir: Path) -> None:
    with pytest.raises(SpecError, match="file not found"):
        load_task(task_dir / "absent.toml")
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[prompt]\n'
                 'template = "prompts/absent.md"\n')
    with pytest.raises(SpecError, match="template file 'prompts/absent.md' not found") as err:
        load_task(path)
    assert err.value.key == "prompt.template"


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


def test_api_key_is_never_accepted_as_the_variable_name(task_dir: Path) -> None:
    path = write(task_dir / "t.toml", '[task]\nname = "t"\nextends = "plane.toml"\n[llm]\n'
                 'api_key_env = "sk-abcdefghijklmnop"\n')
    with pytest.raises(SpecError, match="NAME of an environment variable"):
        load_task(path)


def test_resolved_spec_round_trips_and_redacts_secrets(tmp_path: Path) -> None:
    spec = load_task(TASKS / "bounding.toml", ["llm.extra={api_key = 'hunter2', top_p = 0.9}"])
    text = dumps_toml(spec)
    assert "hunter2" not in text and "<redacted>" in text
    assert resolved_dict(spec)["llm"]["extra"]["top_p"] == 0.9
    # The resolved spec is itself a valid, complete task file.
    out = write(tmp_path / "resolved.toml", text)
    (tmp_path / "prompts").mkdir()
    (tmp_path / "prompts" / "bounding.md").write_text("{{variables}}")
    again = load_task(out)
    assert again.model_dump(exclude={"llm", "task"}) == spec.model_dump(exclude={"llm", "task"})
    assert again.task.name == spec.task.name and again.task.extends is None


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


URL = "https://user:PASS1@llm.example.com:8443/v1?api-key=QKEY2&model=m&X-Amz-Signature=SIG3#access_token=FRAG4"


def test_credentials_in_api_base_are_redacted_everywhere_a_spec_is_shown() -> None:
    spec = load_task(TASKS / "plane.toml", [f"llm.api_base={URL}", "llm.extra={headers = {apiKey = 'HDR5'}}"])
    assert spec.llm.api_base == URL  # the run itself uses the real URL
    text = dumps_toml(spec)
    assert not any(s in text for s in ("PASS1", "QKEY2", "SIG3", "FRAG4", "HDR5", "user")), text
    assert ('api_base = "https://<redacted>@llm.example.com:8443/v1?api-key=<redacted>&model=m'
            '&X-Amz-Signature=<redacted>#access_token=<redacted>"') in text
    out = subprocess.run([LAPP, "tasks", "show", "plane", "--resolved", "--set", f"llm.api_base={URL}"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "llm.example.com:8443/v1" in out.stdout
    assert not any(s in out.stdout for s in ("PASS1", "QKEY2", "SIG3", "FRAG4"))
    plain = "http://127.0.0.1:8000/v1?model=m"  # nothing secret: unchanged
    assert resolved_dict(load_task(TASKS / "plane.toml", [f"llm.api_base={plain}"]))["llm"]["api_base"] == plain
    for path in TASKS.glob("*.toml"):  # no ordinary key is taken for a secret
        assert "<redacted>" not in dumps_toml(load_task(path)), path


def test_a_redacted_spec_reloads_but_refuses_to_send_the_marker(tmp_path: Path) -> None:
    """A run's spec.toml has no credential: eval/play/export reload it; an LLM request must not go out with
    '<redacted>' in it, so check_sendable names every such key in one line each."""
    spec = load_task(TASKS / "plane.toml", [f"llm.api_base={URL}", "llm.extra={api_key = 'hunter2'}"])
    (tmp_path / "prompts").mkdir()
    (tmp_path / "prompts" / "plane.md").write_text("{{variables}}")
    again = load_task(write(tmp_path / "spec.toml", dumps_toml(spec)))
    with pytest.raises(SpecError) as err:
        check_sendable(again)
    assert [p.key for p in err.value.problems] == ["llm.api_base", "llm.extra.api_key"]
    assert "redacted when the spec was saved" in err.value.problems[0].message
    check_sendable(spec)  # the original spec holds the credential: nothing to say
    check_sendable(load_task(tmp_path / "spec.toml", [f"llm.api_base={URL}", "llm.extra={}"]))
