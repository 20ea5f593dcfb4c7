"""Load a task TOML: parse, follow ``extends``, apply ``--set`` overrides, validate, check names."""

from __future__ import annotations

import copy
import importlib.metadata
import re
import sys
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from lapp_cli.registry import close_match
from lapp_cli.spec.errors import SpecError
from lapp_cli.spec.models import TaskSpec

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

BUILTIN_BACKENDS = ("mujoco", "pybullet")
# Keys whose values are secrets wherever they appear (e.g. llm.extra.api_key); *_env keys only name a variable.
SECRET_KEY = re.compile(r"(^|_)(api_?key|key|secret|password|token|authorization|bearer)$", re.IGNORECASE)


def read_toml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(path, None, "file not found") from None
    except OSError as exc:
        raise SpecError(path, None, f"cannot read: {exc.strerror}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(path, None, f"TOML syntax error: {exc}") from None


def deep_merge(base: dict[str, Any], child: dict[str, Any]) -> dict[str, Any]:
    """Tables merge recursively; any other value in ``child`` (lists included) replaces the parent's."""
    out = copy.deepcopy(base)
    for key, value in child.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_raw(path: Path, _chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The merged table of ``path`` and everything it extends (child wins)."""
    path = path.resolve()
    if path in _chain:
        cycle = " -> ".join(p.name for p in (*_chain, path))
        raise SpecError(_chain[-1], "task.extends", f"cycle in extends: {cycle}")
    data = read_toml(path)
    parent_name = data.get("task", {}).get("extends") if isinstance(data.get("task"), dict) else None
    if parent_name is None:
        return data
    if not isinstance(parent_name, str):
        raise SpecError(path, "task.extends", "expected a file name (string)")
    parent = (path.parent / parent_name)
    if not parent.is_file():
        raise SpecError(path, "task.extends", f"extended file {parent_name!r} not found next to it")
    base = load_raw(parent, (*_chain, path))
    for dotted in data["task"].get("replace", []):
        _drop_key(base, str(dotted).split("."))
    return deep_merge(base, data)


def _drop_key(table: dict[str, Any], parts: list[str]) -> None:
    for part in parts[:-1]:
        table = table.get(part, {})
        if not isinstance(table, dict):
            return
    table.pop(parts[-1], None)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b.c=value`` with the value in TOML syntax; a bare word is taken as a string."""
    if "=" not in text:
        raise SpecError("--set", text, "expected KEY=VALUE, e.g. preference.beta=2.0")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    if not key or any(not part for part in key.split(".")):
        raise SpecError("--set", text, "expected a dotted key such as sim.num_envs")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.split("."), value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    data = copy.deepcopy(data)
    for text in overrides:
        parts, value = parse_override(text)
        node = data
        for part in parts[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise SpecError("--set", ".".join(parts), f"{part!r} is not a table")
            node = nxt
        node[parts[-1]] = value
    return data


def _dotted(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _model_at(loc: tuple[Any, ...]) -> type[BaseModel] | None:
    """The pydantic model that owns the key at ``loc`` (to suggest a close field name)."""
    model: Any = TaskSpec
    for part in loc[:-1]:
        if isinstance(part, int) or model is None:
            continue
        field = model.model_fields.get(part)
        if field is None:
            return None
        ann = field.annotation
        args = getattr(ann, "__args__", ()) or ()
        candidates = [ann, *args]
        nested = [c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)]
        inner = [a for c in args for a in getattr(c, "__args__", ()) or ()
                 if isinstance(a, type) and issubclass(a, BaseModel)]
        model = (nested or inner or [None])[0]
    return model


def _format_validation(file: Path | str, exc: ValidationError) -> SpecError:
    err = exc.errors()[0]
    loc = tuple(err["loc"])
    key = _dotted(loc)
    if err["type"] == "extra_forbidden":
        model = _model_at(loc)
        hint = close_match(str(loc[-1]), model.model_fields) if model else ""
        message = f"unknown key{hint}"
    elif err["type"] == "missing":
        message = "required key is missing"
    else:
        got = err.get("input")
        shown = "" if isinstance(got, dict) else f" (got {got!r})"
        message = err["msg"].removeprefix("Value error, ") + shown
    more = len(exc.errors()) - 1
    if more:
        message += f" [and {more} more problem{'s' if more > 1 else ''}]"
    return SpecError(file, key, message)


def find_file(name: str, spec_file: Path) -> Path | None:
    """Resolve a path named in a task file: next to it, one folder up (the project root), or the cwd."""
    candidate = Path(name).expanduser()
    if candidate.is_absolute():
        return candidate if candidate.exists() else None
    for base in (spec_file.parent, spec_file.parent.parent, Path.cwd()):
        if (base / candidate).exists():
            return (base / candidate).resolve()
    return None


def known_backends() -> list[str]:
    names = set(BUILTIN_BACKENDS)
    for ep in importlib.metadata.entry_points(group="lapp.simulators"):
        names.add(ep.name)
    return sorted(names)


def check_names(spec: TaskSpec, file: Path | str) -> None:
    """Names that pydantic cannot check: backends, reward terms, state variables, metrics, files."""
    from lapp_cli.metrics import METRICS
    from lapp_cli.rewards import REWARD_TERMS
    from lapp_cli.state import STATE_VARIABLES

    backends = known_backends()
    if spec.sim.backend not in backends:
        raise SpecError(file, "sim.backend", f"unknown backend {spec.sim.backend!r}"
                        f"{close_match(spec.sim.backend, backends)}; installed: {', '.join(backends)}")
    if spec.sim.backend == "pybullet":  # what PyBullet cannot build is a spec error, not a crash at run time
        from backends.pybullet.support import check_supported

        check_supported(spec.sim, file)
    for name, term in spec.reward.items():
        if name not in REWARD_TERMS:
            raise SpecError(file, f"reward.{name}", f"unknown reward term{close_match(name, REWARD_TERMS)}")
        try:
            REWARD_TERMS.get(name).resolve_params(term.params)
        except ValueError as exc:
            raise SpecError(file, f"reward.{name}", str(exc)) from None
    state_lists = [(f"observation.policy[{i}].name", t.name) for i, t in enumerate(spec.observation.policy)]
    state_lists += [(f"observation.critic[{i}].name", t.name)
                    for i, t in enumerate(spec.observation.critic or [])]
    state_lists += [(f"state.llm[{i}].name", v.name) for i, v in enumerate(spec.state.llm)]
    state_lists += [(f"state.predictor[{i}]", n) for i, n in enumerate(spec.state.predictor)]
    state_lists += [(f"state.predictor_components.{n}", n) for n in spec.state.predictor_components]
    for key, name in state_lists:
        if name not in STATE_VARIABLES:
            raise SpecError(file, key, f"unknown state variable {name!r}{close_match(name, STATE_VARIABLES)}")
    for name, comps in spec.state.predictor_components.items():
        size = STATE_VARIABLES[name].size
        bad = [c for c in comps if not 0 <= c < size]
        if bad:
            raise SpecError(file, f"state.predictor_components.{name}",
                            f"component {bad[0]} out of range 0..{size - 1}")
    for i, crit in enumerate(spec.teacher.criteria):
        for key, metric, params in ((f"teacher.criteria[{i}].metric", crit.metric, crit.params),
                                    (f"teacher.criteria[{i}].gate", crit.gate, crit.gate_params)):
            if metric is None:
                continue
            if metric not in METRICS:
                raise SpecError(file, key, f"unknown metric {metric!r}{close_match(metric, METRICS)}")
            try:
                METRICS.get(metric).resolve_params(params)
            except ValueError as exc:
                raise SpecError(file, key, str(exc)) from None
    if find_file(spec.prompt.template, Path(file)) is None:
        raise SpecError(file, "prompt.template", f"template file {spec.prompt.template!r} not found")


def load_task(path: str | Path, overrides: list[str] | None = None) -> TaskSpec:
    """Parse, merge ``extends``, apply ``--set`` overrides, validate. Raises ``SpecError``."""
    path = Path(path)
    data = apply_overrides(load_raw(path), overrides or [])
    try:
        spec = TaskSpec.model_validate(data)
    except ValidationError as exc:
        where = "--set" if overrides and _touches_overrides(exc, overrides) else path
        raise _format_validation(where, exc) from None
    check_names(spec, path)
    spec._source = path.resolve()  # type: ignore[attr-defined]
    return spec


def _touches_overrides(exc: ValidationError, overrides: list[str]) -> bool:
    key = _dotted(tuple(exc.errors()[0]["loc"]))
    return any(key.startswith(o.split("=", 1)[0].strip()) for o in overrides)


def redact(value: Any) -> Any:
    """A copy with any value under a secret-looking key replaced (run directories store this)."""
    if isinstance(value, dict):
        return {k: ("<redacted>" if SECRET_KEY.search(k) else redact(v)) for k, v in value.items()}
    if isinstance(value, list):
        return [redact(v) for v in value]
    return value


def resolved_dict(spec: TaskSpec) -> dict[str, Any]:
    """The fully resolved spec as plain data, secrets redacted, ``None`` values dropped (TOML has no null)."""
    data = redact(spec.model_dump(mode="json"))
    data["task"].pop("extends", None)  # already merged in: the resolved file stands alone
    data["task"].pop("replace", None)
    return _drop_none(data)


def _drop_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, list):
        return [_drop_none(v) for v in value]
    return value


def dumps_toml(spec: TaskSpec) -> str:
    import tomli_w

    return tomli_w.dumps(resolved_dict(spec))
