"""Load a task TOML: parse, follow ``extends``, apply ``--set`` overrides, validate, check names.

Every problem found in one pass is reported (``SpecError.many``), each against the file that holds the key:
the merged table remembers which layer (grandparent, parent, child, ``--set``) provided each key.
Named tables (``models.NAMED_TABLES``) merge entry by entry like any table; ``table_problems`` checks their
``order``/``enabled`` keys and turns the old list syntax into a one-line migration hint per file and section.
"""

from __future__ import annotations

import copy
import importlib.metadata
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ValidationError

from lapp_cli.registry import close_match
from lapp_cli.spec.errors import OVERRIDES, SpecError
from lapp_cli.spec.models import EXAMPLES, NAMED_TABLES, TABLE_KEYS, TERMINATION_READS, LlmSpec, TaskSpec, table_entries
from lapp_cli.spec.secrets import is_secret_key, looks_secret, redact, shown_value

if TYPE_CHECKING:
    from lapp_cli.state import Family

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

BUILTIN_BACKENDS = ("mujoco", "pybullet", "warp")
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
            key = _dotted(loc)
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

def _dotted(loc: Loc) -> str:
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
        key = _dotted(loc)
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

def is_file(path: Path) -> bool:
    """``path.is_file()``, False for a name the OS rejects (too long, a NUL) instead of raising."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def _exists(path: Path) -> bool:
    try:
        return path.exists()
    except (OSError, ValueError):
        return False


def find_file(name: str, spec_file: Path) -> Path | None:
    """Resolve a path named in a task file: next to it, one folder up (the project root), the cwd, or the
    folder of the shipped tasks and prompts (so a task of your own may name ``prompts/plane.md``)."""
    from lapp_cli.tasks import shipped_dir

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


def known_backends() -> list[str]:
    names = set(BUILTIN_BACKENDS)
    for ep in importlib.metadata.entry_points(group="lapp.simulators"):
        names.add(ep.name)
    return sorted(names)


def labeller_problem(llm: LlmSpec) -> str | None:
    """Why litellm could not route ``llm.labeller`` (resolved offline, exactly as a request would), or None.
    litellm is imported only for an LLM labeller, so validating a scripted task stays fast."""
    from lapp_cli.labels import is_llm

    name = llm.labeller
    if not is_llm(name):
        return None
    from lapp_cli.prompts import import_litellm

    litellm = import_litellm()
    provider = llm.extra.get("custom_llm_provider")
    try:
        litellm.get_llm_provider(name, custom_llm_provider=provider if isinstance(provider, str) else None,
                                 api_base=llm.api_base)
    except Exception:  # litellm raises BadRequestError("LLM Provider NOT provided"); any failure here is fatal later
        prefix = name.split("/", 1)[0] if "/" in name else ""
        known = [getattr(p, "value", str(p)) for p in litellm.provider_list]
        hint = close_match(prefix, known) if prefix else ""
        shown = "" if looks_secret(name) else f" {name!r}"
        return (f"litellm cannot tell which provider serves{shown}{hint}; write PROVIDER/MODEL (e.g. "
                "openai/gpt-4o-mini, anthropic/claude-3-5-haiku-latest, ollama/llama3.1; an OpenAI-compatible "
                "server at llm.api_base: openai/MODEL), 'scripted' or 'replay:FILE'")
    return None


def _robot_family(spec: TaskSpec, file: Path | str, where: Callable[[Loc], str] | None,
                  problems: list[tuple[Loc, str]]) -> Family | None:
    """The robot's family (its state schema), or None with the problem noted.  A robot given as a file
    (``robot = "arm.toml"``) is found like a template and stored as an absolute path."""
    from lapp_backends.robots import resolve_robot

    from lapp_cli.state import FamilyFileError, schema_for

    sim = spec.sim
    if sim.robot.endswith(".toml"):
        origin = where(("sim", "robot")) if where else str(file)
        found = find_file(sim.robot, Path(origin) if Path(origin).is_file() else Path(file))
        if found is None:
            problems.append((("sim", "robot"), f"robot file {sim.robot!r} not found"))
            return None
        sim.robot = str(found)
    try:
        robot = resolve_robot(sim.robot)
        schema = schema_for(sim.robot)
    except (FileNotFoundError, FamilyFileError, ValueError, KeyError, RuntimeError) as exc:
        problems.append((("sim", "robot"), str(exc)))
        return None
    joints = set(robot.joint_names) | set(robot.joint_groups)
    for key in sim.init.default_joint_pos:
        if key not in joints:
            problems.append((("sim", "init", "default_joint_pos", key), f"robot {robot.name!r} has no joint or "
                             f"joint group {key!r}{close_match(key, joints)}"))
    for name in sim.entities:
        if name not in schema.entities:
            problems.append((("sim", "entities", name), f"the {schema.name} family has no entity {name!r} "
                             f"(entities: {', '.join(schema.entities) or 'none'})"))
    built = robot.mjcf is not None or bool(robot.parts)  # the robots whose scene takes objects
    for name in sim.objects if not built else ():
        problems.append((("sim", "objects", name), f"robot {robot.name!r} is built from its description: objects "
                         "go into the scene of a robot given as robot.mjcf or [[part]] tables"))
    parts = [p.name for p in robot.parts]
    for name in sim.parts:
        if name not in parts:
            problems.append((("sim", "parts", name), f"robot {robot.name!r} has no part {name!r} (parts: "
                             f"{', '.join(parts) or 'none'})"))
    if schema.base == "fixed":  # the switches (their parameters alone switch nothing on)
        for name in ("friction", "restitution", "added_mass", "mass_scale", "push_interval_s", "air_start_fraction"):
            if getattr(sim.randomization, name) not in (None, 0.0):
                problems.append((("sim", "randomization", name), f"the {schema.name} family has a fixed base: "
                                 "domain randomisation and pushes are for floating-base robots"))
    for name, needs in TERMINATION_READS.items():  # base_contact (on by default) applies where the family has it
        value = getattr(sim.termination, name)
        if name != "base_contact" and value is not None and needs not in schema:
            problems.append((("sim", "termination", name), f"the {schema.name} family has no {needs!r} to end "
                             "an episode on"))
    return schema


def _unread(loc: Loc, what: str, requires: tuple[str, ...], schema: Family | None) -> list[tuple[Loc, str]]:
    """A problem when ``what`` reads state the robot's family does not have."""
    missing = [n for n in requires if schema is not None and n not in schema]
    if not missing:
        return []
    return [(loc, f"{what} reads {', '.join(missing)}, which the {schema.name} family's state does not have")]  # type: ignore[union-attr]


FREE_SOURCES = ("body_quat", "body_rpy", "body_lin_vel", "body_ang_vel")


def _scene_problems(loc: Loc, var: Any, spec: TaskSpec) -> list[tuple[Loc, str]]:
    """A state entry that reads a task's object (``OBJECT:SITE``, or a free object's pose) the task's
    ``sim.objects`` do not have: found here, before a backend is built."""
    objects = spec.sim.objects
    names = [n for n in var.target.replace(">", ",").split(",") if ":" in n] if var.target else []
    wanted = [(n.partition(":")[0], n.partition(":")[2]) for n in names]
    if var.source in FREE_SOURCES:
        wanted.append((var.target, ""))
    out = []
    for obj, site in wanted:
        if obj not in objects:
            out.append(f"sim.objects has no {obj!r} (objects: {', '.join(objects) or 'none'})")
        elif site and site != "center" and site not in objects[obj].sites:
            out.append(f"sim.objects.{obj} has no site {site!r} (sites: {', '.join(objects[obj].sites) or 'none'})")
        elif not site and objects[obj].fixed:
            out.append(f"sim.objects.{obj} is fixed; {var.source} reads a free object")
    return [(loc, f"{var.name} reads {'; '.join(out)}")] if out else []


def check_names(spec: TaskSpec, file: Path | str, where: Callable[[Loc], str] | None = None) -> None:
    """Names that pydantic cannot check: backends, reward terms, state variables, metrics, files, the prompt
    template's placeholders, the LLM provider.  Every problem is collected; raises ``SpecError.many``."""
    from lapp_cli.metrics import METRICS
    from lapp_cli.rewards import REWARD_TERMS
    from lapp_cli.segments import PAIR_SELECTORS

    problems: list[tuple[Loc, str]] = []
    extra: list[SpecError] = []  # problems of other files (the template), already complete
    schema = _robot_family(spec, file, where, problems)
    known_state: Mapping[str, Any] = schema if schema is not None else {}
    sampling = spec.preference.sampling
    if sampling not in PAIR_SELECTORS:
        problems.append((("preference", "sampling"), f"unknown pair selector {sampling!r}"
                         f"{close_match(sampling, PAIR_SELECTORS)}; installed: {', '.join(PAIR_SELECTORS)}"))
    from lapp_cli.predictor.queries import QUERY_RULES

    rule = spec.preference.queries.rule
    if rule not in QUERY_RULES:
        problems.append((("preference", "queries", "rule"), f"unknown query rule {rule!r}"
                         f"{close_match(rule, QUERY_RULES)}; installed: {', '.join(QUERY_RULES)}"))
    backends = known_backends()
    if spec.sim.backend not in backends:
        problems.append((("sim", "backend"), f"unknown backend {spec.sim.backend!r}"
                         f"{close_match(spec.sim.backend, backends)}; installed: {', '.join(backends)}"))
    elif spec.sim.backend in ("pybullet", "warp"):  # what a backend cannot build is a spec error, not a crash
        import importlib

        support = importlib.import_module(f"lapp_backends.{spec.sim.backend}.support")
        try:
            support.check_supported(spec.sim, file)
        except SpecError as exc:
            problems += [(_loc(p.key or "sim"), p.message) for p in exc.problems]
    for name, term in spec.reward.items():
        if name not in REWARD_TERMS:
            problems.append((("reward", name), f"unknown reward term{close_match(name, REWARD_TERMS)}"))
            continue
        try:
            REWARD_TERMS.get(name).resolve_params(term.params)
        except ValueError as exc:
            problems.append((("reward", name), str(exc)))
        problems += _unread(("reward", name), f"reward term {name!r}", REWARD_TERMS.get(name).requires, schema)
        problems += [p for n in REWARD_TERMS.get(name).requires if n in known_state
                     for p in _scene_problems(("reward", name), known_state[n], spec)]
    state_lists: list[tuple[Loc, str]] = [(("observation", "policy", t.name), t.name)
                                          for t in spec.observation.policy]
    state_lists += [(("observation", "critic", t.name), t.name) for t in spec.observation.critic or []]
    state_lists += [(("state", "llm", v.name), v.name) for v in spec.state.llm]
    state_lists += [(("state", "predictor", n), n) for n in spec.state.predictor]
    state_lists += [(("state", "predictor_components", n), n) for n in spec.state.predictor_components]
    for loc, name in state_lists if schema is not None else ():
        if name not in known_state:
            family = f" for the {schema.name} family" if schema is not None else ""
            problems.append((loc, f"unknown state variable {name!r}{family}{close_match(name, known_state)}"))
    for loc, name in state_lists if schema is not None else ():
        if name in known_state:
            problems += _scene_problems(loc, known_state[name], spec)
    for name, comps in spec.state.predictor_components.items():
        if name not in known_state:
            continue  # reported above
        size = known_state[name].size
        bad = [c for c in comps if not 0 <= c < size]
        if bad:
            problems.append((("state", "predictor_components", name), f"component {bad[0]} out of range "
                             f"0..{size - 1}"))
    metric_uses = [(("teacher", "criteria", crit.name, key), metric, params) for crit in spec.teacher.criteria
                   for key, metric, params in (("metric", crit.metric, crit.params),
                                               ("gate", crit.gate, crit.gate_params))]
    if spec.eval.success is not None:
        metric_uses += [(("eval", "success", "conditions", name, "metric"), cond.metric or name, cond.params)
                        for name, cond in spec.eval.success.conditions.items() if cond.enabled]
    for loc, metric, params in metric_uses:
        if metric is None:
            continue
        if metric not in METRICS:
            problems.append((loc, f"unknown metric {metric!r}{close_match(metric, METRICS)}"))
            continue
        try:
            METRICS.get(metric).resolve_params(params)
        except ValueError as exc:
            problems.append((loc, str(exc)))
        problems += _unread(loc, f"metric {metric!r}", METRICS.get(metric).requires, schema)
        problems += [p for n in METRICS.get(metric).requires if n in known_state
                     for p in _scene_problems(loc, known_state[n], spec)]
    from lapp_cli.prompts import template_name

    name = template_name(spec)
    template = find_file(name, Path(file))
    if template is None:
        key = "template" if spec.prompt.criteria == "staged" else "adaptive_template"
        problems.append((("prompt", key), f"template file {name!r} not found" + (
            "" if key == "template" else f" (prompt.criteria = 'adaptive' uses {name!r})")))
    else:
        extra += _template_problems(template, spec, schema)
    reason = labeller_problem(spec.llm)
    if reason:
        problems.append((("llm", "labeller"), reason))
    where = where or (lambda loc: str(file))
    errors = [SpecError(where(loc), _dotted(loc), message) for loc, message in problems] + extra
    if errors:
        raise SpecError.many(errors)


def _profile_layer(data: dict[str, Any]) -> dict[str, Any]:
    """The table of ``task.profile`` (empty for none or an unknown one: pydantic names the bad value)."""
    from lapp_cli.spec.profiles import PROFILES

    task = data.get("task")
    name = task.get("profile") if isinstance(task, dict) else None
    return copy.deepcopy(PROFILES[name]) if isinstance(name, str) and name in PROFILES else {}


def _template_problems(path: Path, spec: TaskSpec, schema: Mapping[str, Any] | None) -> list[SpecError]:
    """The template's placeholder problems, each as ``TEMPLATE:LINE: message``."""
    from lapp_cli.prompts import template_problems

    try:
        text = read_text(path, "prompt template (Markdown)")
    except SpecError as exc:
        return [exc]
    return [SpecError(f"{path}:{line}" if line else path, None, message)
            for line, message in template_problems(text, [v.name for v in spec.state.llm], schema)]


TRUST_PLUGINS_ENV = "LAPP_TRUST_PLUGINS"


def load_task(path: str | Path, overrides: list[str] | None = None, *, from_run: bool = False) -> TaskSpec:
    """Parse, merge ``extends``, apply ``--set`` overrides, validate. Raises ``SpecError`` (all problems).

    ``from_run``: ``path`` is a run folder's ``spec.toml``.  Run folders are shared and untrusted, so the
    Python plug-ins such a spec names are imported only when the user says so (``LAPP_TRUST_PLUGINS=1``)."""
    path = Path(path)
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
    if spec.task.plugins:  # before the names are checked: plug-ins add reward terms, metrics, ...
        plugin_problems: list[SpecError] = []
        _load_plugins(spec, path, from_run, plugin_problems)
        if plugin_problems:  # the names they would have defined cannot be checked: say only what failed
            raise SpecError.many([*problems, *plugin_problems])
    try:
        check_names(spec, path, lambda loc: layers.origin(loc, data))
    except SpecError as exc:
        problems.append(exc)
    if problems:
        raise SpecError.many(problems)
    return spec


def _load_plugins(spec: TaskSpec, path: Path, from_run: bool, problems: list[SpecError]) -> None:
    import os

    from lapp_cli.plugins import load_task_plugins

    if from_run and os.environ.get(TRUST_PLUGINS_ENV) != "1":
        problems.append(SpecError(path, "task.plugins", f"this run's spec imports Python plug-ins "
                                  f"({', '.join(spec.task.plugins)}); lapp runs no code named by a run folder "
                                  f"unless you trust it: check the files, then set {TRUST_PLUGINS_ENV}=1"))
        return
    try:  # absolute paths, so a run's saved spec finds them from anywhere (eval, resume)
        spec.task.plugins = [str(p) for p in load_task_plugins(spec.task.plugins, path)]
    except SpecError as exc:
        problems.append(exc)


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
