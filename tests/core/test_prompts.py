"""Prompt templates, rendering and serialisation; token counts from litellm's offline counter."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lapp_cli.pairs import PairSet
from lapp_cli.prompts import (
    FILLERS,
    PLACEHOLDERS,
    PromptBuilder,
    count_tokens,
    fmt_compact,
    serialize_segment,
    template_path,
    template_problems,
)
from lapp_cli.spec import SpecError, TaskSpec
from lapp_cli.spec.models import LlmVar
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task
from tests.conftest import LAPP, ROOT, TASKS

GO2_STATE = schema_for("go2")  # the legged family's state schema, as the Go2 has it

TASK_NAMES = ["plane", "stairs", "obstacles", "slope", "wave", "bounding", "cadence_high", "cadence_low", "jump",
              "backflip"]


def walking_pairs(spec: TaskSpec, n: int, seed: int = 0, T: int = 24) -> PairSet:
    """Plausible walking segments (smooth signals, a trot) for every variable the LLM sees."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * 0.02
    segs = {}
    for var in spec.state.llm:
        shape = GO2_STATE.describe(var.name).shape
        base = np.zeros((n, 2, T, *shape))
        if var.name == "command":
            base[..., 0] = rng.uniform(0, 2.2, (n, 2, 1))
        elif var.name == "feet_contacts":
            phase = (np.floor(t / 0.16) % 2).astype(int)
            base[..., [0, 3]] = phase[None, None, :, None]
            base[..., [1, 2]] = 1 - phase[None, None, :, None]
        elif var.name in ("base_height", "ground_height"):
            base[..., 0] = 0.34 + 0.02 * np.sin(2 * np.pi * 3 * t) + rng.normal(0, 0.005, (n, 2, T))
        else:
            base += rng.normal(0, 0.3, base.shape) + np.sin(2 * np.pi * 2 * t)[None, None, :, None] * 0.2
        segs[var.name] = base
    return PairSet.new(segs, meta={"dt": 0.02})


@pytest.mark.unit
@pytest.mark.parametrize("name", TASK_NAMES)
def test_every_task_template_renders_with_generated_variables(name: str) -> None:
    spec = load_task(ROOT / "tasks" / f"{name}.toml")
    pairs = walking_pairs(spec, 7)
    prompts = PromptBuilder(spec).prompts(pairs)
    assert [len(p.index) for p in prompts] == [5, 2]
    system = prompts[0].system
    assert "{{" not in system and "<!--" not in system
    for var in spec.state.llm:  # meaning, unit and shape come from the state registry
        sv = GO2_STATE[var.name]
        assert sv.description in system
        size = GO2_STATE[var.name].size
        assert (f"shape (24, {', '.join(map(str, sv.shape))}) per segment" if size > 1
                else "one value per step, 24 per segment") in system
    for label in "0123":
        assert re.search(rf"^- {label}: ", system, re.MULTILINE), f"rule for label {label} missing"
    assert "exactly one list of 5 values" in system and "[0, 1, 1, 0, 2]" in system
    assert "stage" in system.lower()
    assert "exactly one list of 2 values" in prompts[1].system  # the short last prompt says so
    assert prompts[0].user.count("Pair ") == 5 and prompts[0].user.count("Segment 1") == 5


@pytest.mark.unit
def test_placeholder_errors_are_clear() -> None:
    spec = load_task(ROOT / "tasks" / "jump.toml")
    with pytest.raises(ValueError, match="command.*not in \\[state\\].llm"):
        PromptBuilder(spec, template="{{variables}} {{var:command}}").system(5)
    with pytest.raises(ValueError, match="unknown placeholder"):
        PromptBuilder(spec, template="{{variables}} {{pairs_per_promt}}").system(5)
    with pytest.raises(ValueError, match="no \\{\\{variables\\}\\}"):
        PromptBuilder(spec, template="no variables here")


@pytest.mark.unit
def test_compact_serialisation_is_lossless_at_the_toml_decimals() -> None:
    spec = load_task(ROOT / "tasks" / "plane.toml")
    pairs = walking_pairs(spec, 1, seed=4)
    seg = {k: v[0, 1] for k, v in pairs.segments.items()}
    text = serialize_segment(seg, spec.state.llm, "compact", GO2_STATE)
    assert "[" not in text and "]" not in text
    lines = dict(line.split(": ", 1) for line in text.splitlines())
    assert lines["command.vy"] == "0 (all steps)"  # constant components are printed once
    contacts = lines["feet_contacts"].split()
    assert len(contacts) == 24 and set(contacts) == {"1001", "0110"}  # a trot, FL FR RL RR digits
    for var in spec.state.llm:
        if var.name == "feet_contacts":
            continue
        arr = seg[var.name].reshape(24, -1)
        for j, comp in enumerate(GO2_STATE.describe(var.name).labels or ("",)):
            key = f"{var.name}.{comp}" if comp else var.name
            shown = lines[key].replace(" (all steps)", "").split()
            values = np.array([float(s) for s in shown])
            expect = np.round(arr[:, j], var.decimals)
            np.testing.assert_allclose(values if len(values) > 1 else values.repeat(24), expect, atol=1e-9)


@pytest.mark.unit
def test_number_format_and_display_labels() -> None:
    assert fmt_compact(np.array([0.523, -0.034, 1.5, -0.0001, 0.5, 12.0]), 2) == \
        [".52", "-.03", "1.5", "0", ".5", "12"]
    spec = load_task(ROOT / "tasks" / "plane.toml")
    spec.state.llm = [LlmVar(name="base_height", decimals=3, label="torso_height"),
                      LlmVar(name="feet_contacts", decimals=0)]
    pairs = PairSet.new({"base_height": np.full((1, 2, 24, 1), 0.3412), "feet_contacts": np.ones((1, 2, 24, 4))})
    prompt = PromptBuilder(spec, template="{{variables}}\n{{data_format}}").prompts(pairs)[0]
    assert "torso_height: height of the base" in prompt.system
    assert "torso_height: .341 (all steps)" in prompt.user
    verbose = PromptBuilder(spec, template="{{variables}}", style="verbose").prompts(pairs)[0]
    assert "torso_height: [0.341, 0.341," in verbose.user
    assert "feet_contacts: [[1.000, 1.000, 1.000, 1.000], [1.000," in verbose.user


@pytest.mark.unit
def test_compact_needs_at_most_half_the_tokens_of_verbose() -> None:
    spec = load_task(ROOT / "tasks" / "plane.toml")
    pairs = walking_pairs(spec, 5, seed=1)
    compact = PromptBuilder(spec, style="compact").prompts(pairs)[0]
    verbose = PromptBuilder(spec, style="verbose").prompts(pairs)[0]
    c = count_tokens("gpt-4o-mini", [{"role": "user", "content": compact.user}])
    v = count_tokens("gpt-4o-mini", [{"role": "user", "content": verbose.user}])
    assert 0 < c <= 0.5 * v, (c, v)


@pytest.mark.unit
def test_importing_the_labelling_modules_stays_light() -> None:
    code = ("import sys, lapp_cli.prompts, lapp_cli.segments, lapp_cli.labels, lapp_cli.labels.commands; "
            "heavy = [m for m in ('litellm', 'torch', 'mujoco') if m in sys.modules]; "
            "assert not heavy, heavy")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


BAD_TEMPLATE = """<!-- a comment
over three lines -->
{{variables}}
Say {{foo}} about {{var:feet_heights}}.
{{variables} }
fine: {{ pairs_per_prompt }} and {{var:base_height}}
unclosed {{ here
"""


@pytest.mark.e2e
def test_template_placeholders_are_checked_with_the_task(task_dir: Path) -> None:
    template = task_dir.parent / "prompts" / "bad.md"
    template.write_text(BAD_TEMPLATE)
    task = task_dir / "t.toml"
    task.write_text('[task]\nname = "t"\nextends = "plane.toml"\n[prompt]\ntemplate = "prompts/bad.md"\n')
    with pytest.raises(SpecError) as err:
        load_task(task)
    found = [(p.file, p.message.split(";")[0]) for p in err.value.problems]
    assert found == [(f"{template}:4", "unknown placeholder {{foo}}"),
                     (f"{template}:4", "{{var:feet_heights}} names 'feet_heights', which is not in [state].llm "
                                       "(command, base_lin_vel, base_ang_vel, base_height, base_rpy, feet_contacts)"
                                       ": the model never sees it"),
                     (f"{template}:5", "malformed placeholder '{{variables} }'"),
                     (f"{template}:7", "unclosed placeholder (no '}}') '{{ here'")]
    assert "known: {{variables}}, {{data_format}}" in err.value.problems[0].message
    out = subprocess.run([LAPP, "tasks", "validate", str(task)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.count("\n") == 4 and f"error: {template}:4: unknown" in out.stderr
    # train fails before it creates anything
    runs = task_dir.parent / "runs"
    out = subprocess.run([LAPP, "train", str(task), "--run-dir", str(runs)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2 and "Traceback" not in out.stderr and not runs.exists()
    template.write_text("no placeholder at all <!-- never closed\n")
    with pytest.raises(SpecError) as err:
        load_task(task)
    assert [(p.file, p.message.split(" (")[0]) for p in err.value.problems] == [
        (str(template), "no {{variables}} placeholder"), (f"{template}:1", "unclosed comment '<!--'")]


@pytest.mark.unit
def test_placeholder_names_have_one_source() -> None:
    """The README's table, validation and rendering agree on the names: PLACEHOLDERS is derived from the
    fillers that rendering uses."""
    table = [line for line in (ROOT / "prompts" / "README.md").read_text().splitlines() if line.startswith("| `{{")]
    documented = {name for line in table for name in re.findall(r"\{\{([a-z_:A-Z]+)\}\}", line.split("|")[1])}
    assert documented == set(PLACEHOLDERS)
    spec = load_task(ROOT / "tasks" / "plane.toml")
    every = " ".join(f"{{{{{name}}}}}" for name in FILLERS) + " {{var:base_height}}"
    assert template_problems(every, [v.name for v in spec.state.llm]) == []
    system = PromptBuilder(spec, template=every).system(3)
    assert "{{" not in system and "0 and 1.5 m/s" in system and "[0, 1, 1]" in system


TASK_FILES = sorted(TASKS.glob("*.toml"))


@pytest.mark.unit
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


@pytest.mark.unit
def test_backflip_shows_the_llm_the_unwrapped_pitch() -> None:
    spec = load_task(TASKS / "backflip.toml")
    assert "base_pitch_unwrapped" in [v.name for v in spec.state.llm]
    assert "keep decreasing" in PromptBuilder(spec).system(5)
