"""Read a task TOML: parse, follow ``extends``, apply the profile and ``--set`` overrides, validate against the
schema.  The names a task uses (reward terms, metrics, robots, backends, templates...) are checked by their
owners, composed by ``lapp_cli.validate``: this package imports nothing above it.

Every problem found in one pass is reported (``SpecError.many``), each against the file that holds the key:
the merged table remembers which layer (grandparent, parent, child, ``--set``) provided each key.
Named tables (``models.NAMED_TABLES``) merge entry by entry like any table; ``table_problems`` checks their
``order``/``enabled`` keys and turns the old list syntax into a one-line migration hint per file and section.
"""

from __future__ import annotations

import copy
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from lapp_cli.registry import close_match
from lapp_cli.spec.errors import OVERRIDES, SpecError
from lapp_cli.spec.models import EXAMPLES, NAMED_TABLES, TABLE_KEYS, TaskSpec, table_entries
from lapp_cli.spec.profiles import PROFILES
from lapp_cli.spec.secrets import is_secret_key, looks_secret, redact, shown_value
from lapp_cli.tasks import is_file, shipped_dir

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

Loc = tuple[Any, ...]


# --- reading and merging --------------------------------------------------------------------------------

def read_text(path: Path, what: str = "file") -> str:
    """UTF-8 text of ``path``; a missing, unreadable, non-UTF-8 file or a folder is a SpecError."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise SpecError(path, None, "file not found") from None
    except IsADirectoryError:
        raise SpecError(path, None, f"is a folder; expected a {what}") from None
    except PermissionError:
        raise SpecError(path, None, "cannot read: permission denied") from None
    except OSError as exc:
        raise SpecError(path, None, f"cannot read: {exc.strerror or type(exc).__name__}") from None
    except ValueError:  # a NUL in the name
        raise SpecError(path, None, "not a valid file name") from None
    try:
        return raw.decode("utf-8").removeprefix("\ufeff")
    except UnicodeDecodeError as exc:
        raise SpecError(path, None, f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
                        "save it as UTF-8") from None


def read_toml(path: Path) -> dict[str, Any]:
    text = read_text(path, "task file (TOML)")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(path, None, f"TOML syntax error: {exc}") from None
    except RecursionError:
        raise SpecError(path, None, "TOML nested too deeply") from None


def deep_merge(base: dict[str, Any], child: dict[str, Any]) -> dict[str, Any]:
    """Tables merge recursively; any other value in ``child`` (lists included) replaces the parent's."""
    out = copy.deepcopy(base)
    for key, value in child.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


@dataclass
class Layers:
    """The tables of a task and everything it extends, base first, and ``--set`` last: what each file says,
    so an error names the file that holds the key."""

    files: list[tuple[str, dict[str, Any]]] = field(default_factory=list)

    def merged(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for i, (name, data) in enumerate(self.files):
            task = data.get("task")
            if i and name != OVERRIDES and isinstance(task, dict):  # replace acts on what a file extends
                for dotted in task.get("replace", []):  # a list of strings: checked by load_layers
                    _drop_key(out, dotted.split("."))
            out = deep_merge(out, data)
        return out

    def origin(self, loc: Loc, merged: dict[str, Any]) -> str:
        """The most derived layer that holds the longest prefix of ``loc`` present in ``merged`` (list items
        belong to the file holding the list; a missing key to the file holding its table)."""
        path: list[str] = []
        node: Any = merged
        for part in loc:
            if not isinstance(part, str) or not isinstance(node, dict) or part not in node:
                break
            path.append(part)
            node = node[part]
        for name, data in reversed(self.files):
            if (path or name != OVERRIDES) and _has(data, path):
                return name
        return self.files[-1][0]


def _has(table: Any, path: Sequence[str]) -> bool:
    for part in path:
        if not isinstance(table, dict) or part not in table:
            return False
        table = table[part]
    return True


def load_layers(path: Path, _chain: tuple[Path, ...] = ()) -> Layers:
    """``path`` and the files it extends, base first.  Files are named as the user gave them."""
    data = read_toml(path)
    chain = (*_chain, path.resolve())
    task = data.get("task")
    parent_name = task.get("extends") if isinstance(task, dict) else None
    if parent_name is None:
        return Layers([(str(path), data)])
    if not isinstance(parent_name, str) or not parent_name:
        raise SpecError(path, "task.extends", "expected a file name (string)")
    replace = task.get("replace", [])  # type: ignore[union-attr]
    if not isinstance(replace, list) or not all(isinstance(r, str) for r in replace):
        raise SpecError(path, "task.replace", "expected a list of dotted keys, e.g. [\"reward\"]")
    parent = path.parent / parent_name
    if not is_file(parent):
        shown = parent_name if len(parent_name) <= 80 else parent_name[:80] + "..."
        raise SpecError(path, "task.extends", f"extended file {shown!r} not found next to it")
    if parent.resolve() in chain:  # blamed on the file whose extends closes the loop
        cycle = " -> ".join(p.name for p in (*chain, parent.resolve()))
        raise SpecError(path, "task.extends", f"cycle in extends: {cycle}")
    base = load_layers(parent, chain)
    base.files.append((str(path), data))
    return base


def load_raw(path: Path) -> dict[str, Any]:
    """The merged table of ``path`` and everything it extends (child wins)."""
    return load_layers(path).merged()


def _drop_key(table: dict[str, Any], parts: list[str]) -> None:
    for part in parts[:-1]:
        table = table.get(part, {})
        if not isinstance(table, dict):
            return
    table.pop(parts[-1], None)


_DOTTED_KEY = re.compile(r"[A-Za-z0-9_-]+(\.[A-Za-z0-9_-]+)*")


def parse_override(text: str) -> tuple[list[str], Any]:
    """``a.b.c=value`` with the value in TOML syntax; a bare word is taken as a string.  Errors name the key
    only: the value may be a URL with a credential in it."""
    if "=" not in text:
        shown = text if _DOTTED_KEY.fullmatch(text) and not looks_secret(text) else None
        raise SpecError(OVERRIDES, shown, "expected KEY=VALUE, e.g. preference.beta=2.0")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    if not key or any(not part for part in key.split(".")):
        shown = key if key and not looks_secret(key) else None
        raise SpecError(OVERRIDES, shown, "expected a dotted key such as sim.num_envs before '='")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except (tomllib.TOMLDecodeError, RecursionError):
        value = raw
    return key.split("."), value


def apply_overrides(data: dict[str, Any], overrides: list[str], problems: list[SpecError] | None = None
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    """``data`` with every ``--set`` applied, and the table of the overrides alone (their layer).  A bad
    override is appended to ``problems`` (and skipped) when given, else raised with the others."""
    data, layer = copy.deepcopy(data), {}
    collect = problems is not None
    problems = problems if problems is not None else []
    for text in overrides:
        try:
            parts, value = parse_override(text)
        except SpecError as exc:
            problems.append(exc)
            continue
        for target in (data, layer):
            node = target
            for part in parts[:-1]:
                nxt = node.setdefault(part, {})
                if not isinstance(nxt, dict):
                    if target is data:
                        problems.append(SpecError(OVERRIDES, ".".join(parts), f"{part!r} is not a table"))
                    break
                node = nxt
            else:
                node[parts[-1]] = copy.deepcopy(value)
    if problems and not collect:
        raise SpecError.many(problems)
    return data, layer


# --- named tables ---------------------------------------------------------------------------------------

def _at(table: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        if not isinstance(table, dict):
            return None
        table = table.get(part)
    return table


def _pop(table: dict[str, Any], dotted: str) -> None:
    *parents, last = dotted.split(".")
    for part in parents:
        table = table.get(part)  # type: ignore[assignment]
        if not isinstance(table, dict):
            return
    table.pop(last, None)


def table_problems(layers: Layers, data: dict[str, Any]) -> list[SpecError]:
    """The named-table sections (``NAMED_TABLES``): the old list syntax (one line per file and section, with
    the new syntax), entries without a table, an ``order`` or with a repeated one.  A section in the old
    syntax is taken out of ``data`` (the model's default stands in) so that it is reported once."""
    problems: list[SpecError] = []
    for section in NAMED_TABLES:
        bad_layer = False
        for name, layer in layers.files:
            value = _at(layer, section)
            if value is None or isinstance(value, dict):
                continue
            bad_layer = True
            old = "a list is the old syntax; " if isinstance(value, list) else "expected tables; "
            problems.append(SpecError(name, section, f"{old}write [{section}.NAME] tables, "
                                      f"e.g. {EXAMPLES[section]}"))
        if bad_layer and not isinstance(_at(data, section), dict):
            _pop(data, section)
            continue
        table = _at(data, section)
        if not isinstance(table, dict):
            continue
        orders: dict[int, str] = {}
        for entry_name, entry in list(table.items()):
            loc = (*section.split("."), entry_name)
            where = layers.origin(loc, data)
            key = dotted_key(loc)
            if not isinstance(entry, dict):
                problems.append(SpecError(where, key, f"expected a table, e.g. {EXAMPLES[section]}"))
                del table[entry_name]  # reported once
                continue
            enabled = entry.get("enabled", True)
            if not isinstance(enabled, bool):
                problems.append(SpecError(layers.origin((*loc, "enabled"), data), f"{key}.enabled",
                                          f"expected true or false{shown_value(loc, enabled)}"))
                continue
            if not enabled:
                continue
            weight = entry.get("weight")
            if section == "teacher.criteria" and isinstance(weight, (int, float)) and weight == 0:
                continue  # weight 0 drops the criterion: its order is free
            if "name" in entry:
                problems.append(SpecError(layers.origin((*loc, "name"), data), f"{key}.name",
                                          f"unknown key: the table key ({entry_name!r}) is the "
                                          f"{NAMED_TABLES[section]}; remove it"))
            if section == "state.predictor":
                for extra in sorted(set(entry) - set(TABLE_KEYS)):
                    problems.append(SpecError(layers.origin((*loc, extra), data), f"{key}.{extra}",
                                              f"unknown key{close_match(str(extra), TABLE_KEYS)}; a predictor "
                                              "entry takes only order and enabled (components: "
                                              "state.predictor_components)"))
            order = entry.get("order")
            if "order" not in entry:
                problems.append(SpecError(where, f"{key}.order", "required key is missing: every entry gives "
                                          "an order (entries are listed by it)"))
            elif not isinstance(order, int) or isinstance(order, bool):
                problems.append(SpecError(layers.origin((*loc, "order"), data), f"{key}.order",
                                          f"expected an integer{shown_value(loc, order)}"))
            elif order in orders:
                problems.append(SpecError(layers.origin((*loc, "order"), data), f"{key}.order",
                                          f"order {order} is also that of {orders[order]!r}; orders must be "
                                          "unique in the section"))
            else:
                orders[order] = entry_name
    return problems


def _named_loc(loc: Loc, data: dict[str, Any]) -> Loc:
    """A pydantic location in a named-table section, ``teacher.criteria[1].weight``, with the index replaced
    by the entry's name (``teacher.criteria.height.weight``) when the data gave tables."""
    for section in NAMED_TABLES:
        path = tuple(section.split("."))
        n = len(path)
        if loc[:n] == path and len(loc) > n and isinstance(loc[n], int):
            table = _at(data, section)
            if isinstance(table, dict):
                names = [name for name, _ in table_entries(table)]
                if loc[n] < len(names):
                    return (*path, names[loc[n]], *loc[n + 1:])
    return loc


# --- error messages -------------------------------------------------------------------------------------

def dotted_key(loc: Loc) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _loc(dotted: str) -> Loc:
    """``a.b[2].c`` -> ('a', 'b', 2, 'c'), the inverse of ``_dotted``."""
    out: list[Any] = []
    for part in dotted.split("."):
        name, *indices = part.split("[")
        if name:
            out.append(name)
        out += [int(i.rstrip("]")) for i in indices if i.rstrip("]").isdigit()]
    return tuple(out)


def _model_at(loc: Loc) -> type[BaseModel] | None:
    """The pydantic model that owns the key at ``loc`` (to suggest a close field name)."""
    model: Any = TaskSpec
    for i, part in enumerate(loc[:-1]):
        if isinstance(part, int) or model is None:
            continue
        if i and ".".join(str(p) for p in loc[:i]) in NAMED_TABLES:
            continue  # the entry's name
        field_info = model.model_fields.get(part)
        if field_info is None:
            return None
        ann = field_info.annotation
        args = getattr(ann, "__args__", ()) or ()
        candidates = [ann, *args]
        nested = [c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)]
        inner = [a for c in args for a in getattr(c, "__args__", ()) or ()
                 if isinstance(a, type) and issubclass(a, BaseModel)]
        model = (nested or inner or [None])[0]
    return model


def _format_validation(exc: ValidationError, where: Callable[[Loc], str], data: dict[str, Any] | None = None
                       ) -> SpecError:
    """Every pydantic error as one problem: file (the layer holding the key), dotted key, message."""
    problems: list[SpecError] = []
    seen: set[tuple[str, str]] = set()
    for err in exc.errors():
        loc = _named_loc(tuple(err["loc"]), data) if data is not None else tuple(err["loc"])
        key = dotted_key(loc)
        if err["type"] == "extra_forbidden":
            model = _model_at(loc)
            fields = [n for n, f in model.model_fields.items() if not f.exclude] if model else []
            if len(loc) > 3 and ".".join(map(str, loc[:-2])) in NAMED_TABLES:
                fields += list(TABLE_KEYS)
            hint = close_match(str(loc[-1]), fields) if fields else ""
            if is_secret_key(str(loc[-1])):
                hint += "; never put a key in a task file: name its environment variable in llm.api_key_env"
            message = f"unknown key{hint}"
        elif err["type"] == "missing":
            message = "required key is missing"
        else:
            message = err["msg"].removeprefix("Value error, ") + shown_value(loc, err.get("input"))
        if (key, message) not in seen:  # a union reports one bad value once per member
            seen.add((key, message))
            problems.append(SpecError(where(loc), key, message))
    return SpecError.many(problems)


# --- names pydantic cannot check ------------------------------------------------------------------------

def _exists(path: Path) -> bool:
    try:
        return path.exists()
    except (OSError, ValueError):
        return False


def find_file(name: str, spec_file: Path) -> Path | None:
    """Resolve a path named in a task file: next to it, one folder up (the project root), the cwd, or the
    folder of the shipped tasks and prompts (so a task of your own may name ``prompts/plane.md``)."""
    try:
        candidate = Path(name).expanduser()
    except RuntimeError:  # ~user that does not exist
        return None
    if candidate.is_absolute():
        return candidate if _exists(candidate) else None
    for base in (spec_file.parent, spec_file.parent.parent, Path.cwd(), shipped_dir()):
        if _exists(base / candidate):
            return (base / candidate).resolve()
    return None


def _profile_layer(data: dict[str, Any]) -> dict[str, Any]:
    """The table of ``task.profile`` (empty for none or an unknown one: pydantic names the bad value)."""
    task = data.get("task")
    name = task.get("profile") if isinstance(task, dict) else None
    return copy.deepcopy(PROFILES[name]) if isinstance(name, str) and name in PROFILES else {}


@dataclass
class Loaded:
    """A task read and validated against the schema; its names are not checked yet (``lapp_cli.validate``)."""

    spec: TaskSpec
    where: Callable[[Loc], str]  # the file (layer) that holds the key at a location
    problems: list[SpecError]  # bad --set items and named-table problems, reported with those of the names


def read_spec(path: Path, overrides: list[str] | None = None) -> Loaded:
    """Parse, merge ``extends``, the profile and ``--set`` overrides, validate against the schema.  Raises
    ``SpecError`` (every problem found so far) when the schema rejects the tables."""
    problems: list[SpecError] = []  # bad --set items, reported with whatever else is wrong
    try:
        layers = load_layers(path)
        data, layer = apply_overrides(layers.merged(), overrides or [], problems)
        profile = _profile_layer(data)
        if profile:  # between the task files and --set: it wins over the files, --set wins over it
            layers.files.append((f"profile {data['task']['profile']}", profile))
            data, layer = apply_overrides(layers.merged(), overrides or [], [])  # bad items: reported above
        if layer:
            layers.files.append((OVERRIDES, layer))
        problems += table_problems(layers, data)
        try:
            spec = TaskSpec.model_validate(data)
        except ValidationError as exc:
            raise SpecError.many([*problems, _format_validation(exc, lambda loc: layers.origin(loc, data), data)]
                                 ) from None
    except RecursionError:  # a table nested thousands deep
        raise SpecError(path, None, "nested too deeply") from None
    spec = spec.model_copy(update={"source_file": path.resolve()})  # a field no file may set: not validated
    return Loaded(spec, lambda loc: layers.origin(loc, data), problems)


def resolved_dict(spec: TaskSpec) -> dict[str, Any]:
    """The fully resolved spec as plain data, secrets redacted, ``None`` values dropped (TOML has no null)."""
    data = redact(spec.model_dump(mode="json"))
    data["task"].pop("extends", None)  # already merged in: the resolved file stands alone
    data["task"].pop("replace", None)
    for section in NAMED_TABLES:  # ordered lists -> named tables, numbered 10, 20, ... in list order
        *parents, last = section.split(".")
        table = data
        for part in parents:
            table = table[part]
        entries = table.get(last)
        if isinstance(entries, list):
            table[last] = {(e if isinstance(e, str) else e.pop("name")): {
                **({} if isinstance(e, str) else e), "order": 10 * (i + 1)} for i, e in enumerate(entries)}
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
