"""Prompt rendering: a task's template (system message) plus its segment pairs (user message).

Templates live in ``prompts/<task>.md``; their placeholder syntax is documented in ``prompts/README.md``.
The variable descriptions are generated from ``lapp_cli.state`` so they never drift from the data.

Two serialisations of the numbers:

- ``compact`` (default): one line per component, the TOML's decimals per variable, no leading zero
  (``.52``, ``-.03``), trailing zeros cut, a component that never changes printed once, binary variables
  (unit ``0/1``, e.g. feet contacts) as one digit group per step (``1101``), no brackets.
- ``verbose``: whole arrays per variable with 3 decimals, the paper's style, kept for comparison.

litellm is imported lazily (``import_litellm``) with its price map read offline.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from lapp_cli.spec.errors import SpecError, SpecProblem
from lapp_cli.spec.loader import find_file, read_text
from lapp_cli.state import StateVar, schema_for

if TYPE_CHECKING:
    from lapp_cli.pairs import PairSet
    from lapp_cli.spec.models import LlmVar, TaskSpec

Style = Literal["compact", "verbose"]
PLACEHOLDER = re.compile(r"\{\{\s*([a-z_]+)(?::([A-Za-z0-9_]+))?\s*\}\}")
COMMENT = re.compile(r"<!--.*?-->\s*", re.DOTALL)
# The model whose tokenizer and prices stand in when the labeller is not an LLM (the paper's model).
REFERENCE_MODEL = "gpt-4o-mini"


def import_litellm() -> Any:
    """litellm with its bundled price map (no network at import) and no tokenizer downloads."""
    os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
    import litellm

    litellm.disable_hf_tokenizer_download = True
    litellm.suppress_debug_info = True
    return litellm


def count_tokens(model: str, messages: Sequence[Mapping[str, str]]) -> int:
    """Tokens of a chat request by litellm's offline counter (the provider's tokenizer where bundled)."""
    return int(import_litellm().token_counter(model=model, messages=list(messages)))


def template_name(spec: TaskSpec) -> str:
    """The template the task's ``prompt.criteria`` picks: ``template`` (staged), or ``adaptive_template``
    (by default the template's name with ``.adaptive`` before ``.md``)."""
    prompt = spec.prompt
    if prompt.criteria == "staged":
        return prompt.template
    if prompt.adaptive_template:
        return prompt.adaptive_template
    stem, dot, ext = prompt.template.rpartition(".")
    return f"{stem}.adaptive.{ext}" if dot else f"{prompt.template}.adaptive"


def template_path(spec: TaskSpec) -> Path:
    """The template file the task uses (``template_name``): next to the task file, its parent, the cwd, or
    the shipped ``prompts/`` folder."""
    source = Path(spec.source_file or Path.cwd() / "task.toml")
    found = find_file(template_name(spec), source)
    if found is None:
        raise FileNotFoundError(f"prompt template {template_name(spec)!r} not found")
    return found


@dataclass(frozen=True)
class Prompt:
    """One request: the chat messages and the pairs (row indices into the PairSet) it asks about."""

    system: str
    user: str
    index: np.ndarray

    @property
    def messages(self) -> list[dict[str, str]]:
        return [{"role": "system", "content": self.system}, {"role": "user", "content": self.user}]


def display_name(var: LlmVar) -> str:
    return var.label or var.name


def _is_binary(sv: StateVar) -> bool:
    return sv.unit == "0/1"


def _component_names(sv: StateVar) -> list[str]:
    """Names of the flattened components, e.g. ['x', 'y', 'z'] or ['FL.x', ...] for (4, 3)."""
    if sv.size == 1:
        return [""]
    if len(sv.shape) == 1:
        return list(sv.labels) if len(sv.labels) == sv.size else [str(i) for i in range(sv.size)]
    rows, cols = sv.shape[0], sv.size // sv.shape[0]
    row_names = ("FL", "FR", "RL", "RR") if rows == 4 else tuple(str(i) for i in range(rows))
    col_names = sv.labels if len(sv.labels) == cols else tuple(str(i) for i in range(cols))
    return [f"{r}.{c}" for r in row_names for c in col_names]


def fmt_compact(values: np.ndarray, decimals: int) -> list[str]:
    """Numbers with ``decimals`` places, no leading zero, no trailing zeros, no negative zero."""
    out = []
    for x in np.round(np.asarray(values, dtype=np.float64), decimals):
        if not np.isfinite(x):
            out.append(str(x))
            continue
        s = f"{x:.{decimals}f}"
        if "." in s:
            s = s.rstrip("0").rstrip(".")
        if s in ("-0", ""):
            s = "0"
        if s.startswith("0."):
            s = s[1:]
        elif s.startswith("-0."):
            s = "-" + s[2:]
        out.append(s)
    return out


def serialize_segment(segment: Mapping[str, np.ndarray], llm_vars: Sequence[LlmVar], style: Style,
                      schema: Mapping[str, StateVar]) -> str:
    """One segment (``name -> (T, *shape)``) as text lines, one block per variable in ``llm_vars`` order."""
    lines: list[str] = []
    for var in llm_vars:
        sv = schema[var.name]
        arr = np.asarray(segment[var.name], dtype=np.float64).reshape(len(segment[var.name]), -1)
        name = display_name(var)
        if style == "verbose":
            rows = [f"{x:.3f}" for x in arr[:, 0]] if arr.shape[1] == 1 else \
                ["[" + ", ".join(f"{x:.3f}" for x in row) + "]" for row in arr]
            lines.append(f"{name}: [" + ", ".join(rows) + "]")
            continue
        if _is_binary(sv):
            digits = (arr > 0.5).astype(int)
            lines.append(f"{name}: " + " ".join("".join(map(str, row)) for row in digits))
            continue
        for j, comp in enumerate(_component_names(sv)):
            values = fmt_compact(arr[:, j], var.decimals)
            key = f"{name}.{comp}" if comp else name
            if len(set(values)) == 1:
                lines.append(f"{key}: {values[0]} (all steps)")
            else:
                lines.append(f"{key}: " + " ".join(values))
    return "\n".join(lines)


def describe_variables(llm_vars: Sequence[LlmVar], segment_length: int, style: Style,
                       schema: Mapping[str, StateVar]) -> str:
    """The generated ``{{variables}}`` block: meaning, unit, frame, shape and component order."""
    items = []
    for i, var in enumerate(llm_vars, 1):
        sv = schema[var.name]
        shape = f"shape ({', '.join(str(d) for d in (segment_length, *sv.shape))}) per segment" if sv.size > 1 \
            else f"one value per step, {segment_length} per segment"
        comps = _component_names(sv)
        order = f"; components in order: {' '.join(comps)}" if sv.size > 1 else ""
        frame = f", frame: {sv.frame}" if sv.frame not in ("-", "") else ""
        unit = "0 or 1" if _is_binary(sv) else sv.unit
        shown = f"shown to {var.decimals} decimal{'s' if var.decimals != 1 else ''}" \
            if style == "compact" and not _is_binary(sv) else ""
        extra = f"; {shown}" if shown else ""
        items.append(f"{i}. {display_name(var)}: {sv.description}. Unit: {unit}{frame}; {shape}{order}{extra}.")
    return "\n".join(items)


def describe_format(llm_vars: Sequence[LlmVar], segment_length: int, style: Style,
                    schema: Mapping[str, StateVar]) -> str:
    """The generated ``{{data_format}}`` paragraph: how the numbers in the user message are laid out."""
    if style == "verbose":
        return (f"Data layout: each variable is one line holding its whole array, {segment_length} rows (one per "
                "step, oldest first) of its components, every number with 3 decimals.")
    text = (f"Data layout: every component of a variable is one line, \"variable.component: \" followed by its "
            f"{segment_length} values from the oldest step to the newest, separated by spaces; a variable with "
            "one component has no \".component\". Numbers leave out the leading zero and trailing zeros "
            "(.5 means 0.50, -.03 means -0.03). A line ending in \"(all steps)\" holds one value that stayed the "
            "same for the whole segment.")
    binary = [v for v in llm_vars if _is_binary(schema[v.name])]
    for var in binary:
        comps = " ".join(_component_names(schema[var.name]))
        text += (f" {display_name(var)} is one line of {segment_length} digit groups, one group per step, digits "
                 f"in the order {comps}: 1 = on the ground, 0 = in the air.")
    return text


def reply_example(n: int) -> str:
    pattern = [0, 1, 1, 0, 2, 1, 0, 0, 1, 3]
    return "[" + ", ".join(str(pattern[i % len(pattern)]) for i in range(n)) + "]"


@dataclass(frozen=True)
class _Fill:
    """What a placeholder is filled from: one system message's settings."""

    spec: TaskSpec
    llm_vars: Sequence[LlmVar]
    style: Style
    n_pairs: int
    T: int
    dt: float


# The one list of placeholder names: rendering fills these in, validation (``template_problems``) accepts them.
FILLERS: dict[str, Callable[[_Fill], str]] = {
    "variables": lambda f: describe_variables(f.llm_vars, f.T, f.style, schema_for(f.spec.sim.robot)),
    "data_format": lambda f: describe_format(f.llm_vars, f.T, f.style, schema_for(f.spec.sim.robot)),
    "segment_length": lambda f: str(f.T),
    "segment_seconds": lambda f: f"{f.T * f.dt:.3g}",
    "step_seconds": lambda f: f"{f.dt:.3g}",
    "pairs_per_prompt": lambda f: str(f.n_pairs),
    "reply_example": lambda f: reply_example(f.n_pairs),
    "command_vx_range": lambda f: "{:g} and {:g} m/s".format(*f.spec.sim.commands.lin_vel_x),
    "task_description": lambda f: f.spec.task.description,
}
VAR = "var"  # {{var:NAME}}: the displayed name of a state variable in [state].llm
PLACEHOLDERS = (*FILLERS, f"{VAR}:NAME")
REQUIRED = "variables"


# placeholders filled from a state entry only some robot families have
PLACEHOLDER_NEEDS = {"command_vx_range": "command"}


def template_problems(raw: str, shown: Collection[str], state: Collection[str] | None = None
                      ) -> list[tuple[int, str]]:
    """Every placeholder of template text ``raw`` that rendering would reject, as (line in the file, problem);
    line 0 = the whole file.  ``shown`` = the state names in [state].llm (what ``{{var:NAME}}`` may name);
    ``state`` = the robot family's state names (None: not checked)."""
    problems: list[tuple[int, str]] = []
    # Comments are blanked, not removed, so the offsets (and line numbers) stay those of the file.
    text = COMMENT.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), raw)

    def line_of(offset: int) -> int:
        return text.count("\n", 0, offset) + 1

    if "<!--" in text:
        problems.append((line_of(text.index("<!--")), "unclosed comment '<!--' (end it with '-->')"))
    found: set[str] = set()
    for match in PLACEHOLDER.finditer(text):
        key, arg = match.group(1), match.group(2)
        line = line_of(match.start())
        if key == VAR and arg is not None:
            if arg not in shown:
                problems.append((line, f"{{{{{VAR}:{arg}}}}} names {arg!r}, which is not in [state].llm "
                                 f"({', '.join(shown) or 'empty'}): the model never sees it"))
        elif key not in FILLERS or arg is not None:
            problems.append((line, f"unknown placeholder {match.group(0)}; known: "
                             + ", ".join(f"{{{{{p}}}}}" for p in PLACEHOLDERS)))
        elif state is not None and PLACEHOLDER_NEEDS.get(key, "") not in (*state, ""):
            problems.append((line, f"{match.group(0)} is filled from {PLACEHOLDER_NEEDS[key]!r}, which this "
                             "robot's family does not have"))
        found.add(key)
    rest = PLACEHOLDER.sub(lambda m: " " * len(m.group(0)), text)
    for match in re.finditer(r"\{\{", rest):
        if match.start() > 0 and rest[match.start() - 1] == "{":
            continue  # one run of braces is one problem
        line_end = rest.find("\n", match.start())
        snippet = rest[match.start():line_end if line_end >= 0 else len(rest)]
        close = snippet.find("}}")
        snippet = (snippet[:close + 2] if close >= 0 else snippet).strip()[:40]
        what = "malformed placeholder" if "}" in snippet else "unclosed placeholder (no '}}')"
        problems.append((line_of(match.start()), f"{what} {snippet!r}; write {{{{name}}}} or {{{{{VAR}:NAME}}}}"))
    if REQUIRED not in found:
        problems.append((0, f"no {{{{{REQUIRED}}}}} placeholder (required: it lists the data the model sees)"))
    return sorted(problems, key=lambda p: p[0])


def problems(spec: TaskSpec, family: Collection[str] | None) -> list[SpecProblem]:
    """The task's template (``template_name``): found from the task file, and every placeholder rendering
    would reject, each as ``TEMPLATE:LINE: message`` (``family``: the robot's state names, None: unchecked)."""
    name = template_name(spec)
    path = find_file(name, Path(spec.source_file or Path.cwd() / "task.toml"))
    if path is None:
        key = "template" if spec.prompt.criteria == "staged" else "adaptive_template"
        return [SpecProblem(("prompt", key), f"template file {name!r} not found" + (
            "" if key == "template" else f" (prompt.criteria = 'adaptive' uses {name!r})"))]
    try:
        text = read_text(path, "prompt template (Markdown)")
    except SpecError as exc:
        return [SpecProblem((), exc.message, exc.file)]
    return [SpecProblem((), message, f"{path}:{line}" if line else str(path))
            for line, message in template_problems(text, [v.name for v in spec.state.llm], family)]


class PromptBuilder:
    """Renders a task's prompts. ``style`` defaults to the TOML's ``prompt.serialization``."""

    def __init__(self, spec: TaskSpec, template: str | None = None, style: Style | None = None) -> None:
        self.spec = spec
        self.style: Style = style or spec.prompt.serialization
        raw = template if template is not None else template_path(spec).read_text(encoding="utf-8")
        self.llm_vars = list(spec.state.llm)
        self.schema = schema_for(spec.sim.robot)
        problems = template_problems(raw, [v.name for v in self.llm_vars], self.schema)
        if problems:  # a task file's template was checked by load_task; this catches a template given here
            raise ValueError("prompt template: " + "; ".join(f"line {line}: {msg}" if line else msg
                                                             for line, msg in problems))
        self.template = COMMENT.sub("", raw).strip() + "\n"
        self._system: dict[tuple[int, int, float], str] = {}

    def system(self, n_pairs: int, segment_length: int | None = None, dt: float | None = None) -> str:
        T = segment_length or self.spec.prompt.segment_length
        dt = dt or self.spec.sim.policy_dt
        key = (n_pairs, T, dt)
        if key not in self._system:
            self._system[key] = self._render(n_pairs, T, dt)
        return self._system[key]

    def _render(self, n_pairs: int, T: int, dt: float) -> str:
        shown = {v.name: display_name(v) for v in self.llm_vars}
        fill = _Fill(self.spec, self.llm_vars, self.style, n_pairs, T, dt)

        def substitute(match: re.Match[str]) -> str:  # the template passed template_problems in __init__
            key, arg = match.group(1), match.group(2)
            return shown[arg] if key == VAR else FILLERS[key](fill)

        return PLACEHOLDER.sub(substitute, self.template)

    def user(self, pairs: PairSet, index: Sequence[int]) -> str:
        blocks = []
        for k, i in enumerate(index, 1):
            parts = [f"Pair {k}"]
            for side in (0, 1):
                seg = {v.name: pairs.segments[v.name][i, side] for v in self.llm_vars}
                parts.append(f"Segment {side}\n{serialize_segment(seg, self.llm_vars, self.style, self.schema)}")
            blocks.append("\n".join(parts))
        return "\n\n".join(blocks)

    def prompts(self, pairs: PairSet, pairs_per_prompt: int | None = None) -> list[Prompt]:
        """All prompts for ``pairs``, ``pairs_per_prompt`` pairs each (the last one may hold fewer)."""
        missing = [v.name for v in self.llm_vars if v.name not in pairs.segments]
        if missing:
            raise KeyError(f"the pairs lack state variable(s) {', '.join(missing)} named in [state].llm")
        k = pairs_per_prompt or self.spec.prompt.pairs_per_prompt
        dt = float(pairs.meta.get("dt") or self.spec.sim.policy_dt)
        out = []
        for start in range(0, len(pairs), k):
            index = np.arange(start, min(start + k, len(pairs)))
            out.append(Prompt(self.system(len(index), pairs.segment_length, dt), self.user(pairs, index), index))
        return out
