"""The named-state contract: what a backend fills and everything above it reads, per robot family.

A backend fills a dictionary ``state[name] -> tensor (num_envs, *shape)`` every policy step.  Policy
observations, env-reward terms, the LLM's state variables, predictor inputs and metrics are all built
from this dictionary by name, so a new backend that fills it reuses everything above it.

Which names exist, and their shapes, units and frames, is data: a robot description names its family
(``family = "legged"``) and the family file (``<family>.family.toml`` next to the robot description, or a
built-in one in ``lapp_backends/robots``) declares the state schema.  ``schema_for(robot)`` reads it once.

Importing this module stays cheap (no torch, no simulator).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lapp_backends.robots import family_file, resolve_robot

from lapp_cli.registry import close_match
from lapp_cli.spec.errors import SpecProblem
from lapp_cli.spec.loader import find_file
from lapp_cli.spec.models import TERMINATION_READS

if TYPE_CHECKING:
    from lapp_cli.spec.models import TaskSpec

# The legged family's foot labels in the Go2's order: the per-foot metrics' ``foot`` parameter names these.
FEET = ("FL", "FR", "RL", "RR")

BASES = ("floating", "fixed")
FILLS = ("legged", "articulated")

# What the articulated fill (any fixed-base robot) can fill an entry from: its ``source`` key.
SOURCES = {
    "joint_pos": "joint angles", "joint_vel": "joint velocities",
    "joint_pos_rel": "joint angles minus the default pose", "torques": "actuator torques of the last physics step",
    "joint_limit_violation": "how far each joint is outside its soft limits",
    "site_pos": "world position of the MJCF site named by target",
    "entity_pos": "world position of the family entity named by target",
    "site_to_entity": "vector from a site to an entity, target = \"site>entity\"",
    "position": "world position of each point of target (\"a\" or \"a,b,c\"): a site, a body or an entity",
    "distance": "distance from each point before '>' to the one after, target = \"a,b>c\"",
    "body_quat": "orientation (w x y z) of the free body named by target",
    "body_rpy": "roll, pitch, yaw (ZYX Euler) of the free body named by target",
    "body_lin_vel": "world linear velocity of the free body named by target",
    "body_ang_vel": "world angular velocity of the free body named by target",
    "step": "kept by the step bookkeeping; the entry's name says which (actions, last_actions, joint_acc, time)",
}
STEP_ENTRIES = ("actions", "last_actions", "joint_acc", "time")
JOINT_SOURCES = ("joint_pos", "joint_vel", "joint_pos_rel", "torques", "joint_limit_violation")


@dataclass(frozen=True)
class StateVar:
    """One named entry of the state dictionary."""

    name: str
    shape: tuple[int, ...]
    unit: str
    frame: str
    description: str
    labels: tuple[str, ...] = ()  # names of the components along the last axis, when meaningful
    source: str = ""  # what a generic fill reads it from (e.g. "joint_pos", "site_pos"); "" = the family's fill
    target: str = ""  # the site or entity a source reads, when it reads one
    needs: tuple[str, ...] = ()  # entries the backend must also keep to fill this one (its step history)

    @property
    def size(self) -> int:
        return math.prod(self.shape)


@dataclass(frozen=True)
class Entity:
    """A scene entity of a family (a goal point, ...), placed anew at each reset inside [low, high]."""

    name: str
    kind: str  # "goal": a point the robot does not touch, drawn uniformly in the box
    low: tuple[float, float, float]
    high: tuple[float, float, float]
    description: str = ""


@dataclass(frozen=True)
class Family(Mapping[str, StateVar]):
    """A robot family: its state schema (a mapping name -> ``StateVar``), how it is spawned, its entities."""

    name: str
    description: str
    base: str  # "floating": free base spawned on terrain tiles; "fixed": welded to the world
    fill: str  # which named-state fill the backends run for it ("legged" or "articulated")
    variables: dict[str, StateVar]
    entities: dict[str, Entity] = field(default_factory=dict)
    source: Path = field(default=Path(), compare=False)

    def __getitem__(self, name: str) -> StateVar:
        return self.variables[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self.variables)

    def __len__(self) -> int:
        return len(self.variables)

    def closure(self, reads: Iterable[str] | None) -> list[str]:
        """The entries a backend keeps for a task that reads ``reads`` (None: all): those, what they need to be
        filled, ``actions`` and the ``command`` where the family has one (its draws share each env's random
        stream with the spawns: skipping them would change every later episode); in schema order.  Unknown
        names raise ``KeyError``."""
        if reads is None:
            return list(self.variables)
        todo, keep = [*reads, "actions", *(["command"] if "command" in self.variables else [])], set()
        while todo:
            name = todo.pop()
            if name not in keep:
                keep.add(self.describe(name).name)
                todo += self.variables[name].needs
        return [n for n in self.variables if n in keep]

    def describe(self, name: str) -> StateVar:
        """The entry for ``name``, or ``KeyError`` naming the family and its known names."""
        try:
            return self.variables[name]
        except KeyError:
            known = ", ".join(sorted(self.variables))
            raise KeyError(f"unknown state variable {name!r} for the {self.name} family; known: {known}") from None


class FamilyFileError(ValueError):
    """A family file that cannot be read as a state schema; the message names the file and the key."""


def _resolve_dim(value: Any, groups: Mapping[str, tuple[str, ...]], where: str) -> int:
    if isinstance(value, str):
        if value not in groups:
            raise FamilyFileError(f"{where}: unknown group {value!r} (the robot has: {', '.join(groups)})")
        return len(groups[value])
    if isinstance(value, int) and not isinstance(value, bool) and value > 0:
        return value
    raise FamilyFileError(f"{where}: a shape entry is a positive integer or a group name, not {value!r}")


def parse_family(data: Mapping[str, Any], groups: Mapping[str, tuple[str, ...]], path: Path) -> Family:
    """A ``Family`` from a family file's tables; ``groups`` (e.g. feet, joints -> labels) resolve its shapes."""
    head = data.get("family")
    if not isinstance(head, dict) or "name" not in head:
        raise FamilyFileError(f"{path}: [family] with a name is required")
    base = head.get("base", "floating")
    if base not in BASES:
        raise FamilyFileError(f"{path}: family.base must be one of {', '.join(BASES)}, not {base!r}")
    subst = {g: " ".join(labels) for g, labels in groups.items()}
    variables: dict[str, StateVar] = {}
    for name, table in (data.get("state") or {}).items():
        where = f"{path}: state.{name}"
        try:
            shape = tuple(_resolve_dim(d, groups, f"{where}.shape") for d in table["shape"])
            labels = table.get("labels", ())
            if isinstance(labels, str):
                if labels not in groups:
                    raise FamilyFileError(f"{where}.labels: unknown group {labels!r}")
                labels = groups[labels]
            variables[name] = StateVar(
                name, shape, str(table["unit"]), str(table["frame"]), str(table["description"]).format(**subst),
                tuple(str(x) for x in labels), str(table.get("source", "")), str(table.get("target", "")),
                tuple(str(x) for x in table.get("needs", ())))
        except KeyError as exc:
            raise FamilyFileError(f"{where}: missing key {exc.args[0]!r} (each entry needs shape, unit, frame, "
                                  "description)") from None
    entities = {}
    for name, table in (data.get("entities") or {}).items():
        try:
            entities[name] = Entity(name, str(table.get("kind", "goal")), tuple(map(float, table["low"])),
                                    tuple(map(float, table["high"])), str(table.get("description", "")))
        except (KeyError, TypeError, ValueError):
            raise FamilyFileError(f"{path}: entities.{name} needs low and high, three numbers each") from None
    fill = str(head.get("fill", head["name"]))
    if fill not in FILLS:
        raise FamilyFileError(f"{path}: family.fill must be one of {', '.join(FILLS)}, not {fill!r}")
    if "actions" not in variables:
        raise FamilyFileError(f"{path}: every family declares state.actions (the policy's output, per joint)")
    for var in variables.values():
        unknown = [n for n in var.needs if n not in variables]
        if unknown:
            raise FamilyFileError(f"{path}: state.{var.name}.needs names unknown entries {unknown}")
    if fill == "articulated":
        for var in variables.values():
            _check_source(var, entities, path)
    return Family(str(head["name"]), str(head.get("description", "")), base, fill, variables, entities, path)


def _check_source(var: StateVar, entities: Mapping[str, Entity], path: Path) -> None:
    where = f"{path}: state.{var.name}.source"
    if var.source not in SOURCES:
        raise FamilyFileError(f"{where}: {var.source!r} is not one of {', '.join(SOURCES)}")
    if var.source == "step" and var.name not in STEP_ENTRIES:
        raise FamilyFileError(f"{where}: 'step' entries are named {', '.join(STEP_ENTRIES)}")
    wanted = {"entity_pos": [var.target], "site_to_entity": var.target.split(">")[1:]}.get(var.source, [])
    if var.source not in ("step", *JOINT_SOURCES) and not var.target:
        raise FamilyFileError(f"{where}: {var.source!r} needs a target")
    if var.source == "distance" and (var.target.count(">") != 1 or not all(var.target.split(">"))):
        raise FamilyFileError(f"{where}: a distance's target is \"a,b>c\" (points, '>', one point), not "
                              f"{var.target!r}")
    for entity in wanted:
        if entity not in entities:
            raise FamilyFileError(f"{where}: no entity {entity!r} (entities: {', '.join(entities) or 'none'})")


def load_family(path: Path, groups: Mapping[str, tuple[str, ...]]) -> Family:
    import tomllib

    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise FamilyFileError(f"{path}: not a readable TOML family file ({exc})") from None
    return parse_family(data, groups, path)


@functools.cache
def schema_for(robot: str = "go2") -> Family:
    """The state schema of a robot (a ``[sim] robot`` value: a built-in name, a robot file, ``menagerie:X``)."""
    found = resolve_robot(robot)
    return load_family(family_file(found), found.groups)  # its shapes resolved against this robot's groups


# --- what a task names of the robot's family, checked at load time (``lapp_cli.validate``) ---------------

FREE_SOURCES = ("body_quat", "body_rpy", "body_lin_vel", "body_ang_vel")


def family_problems(spec: TaskSpec, robot_file: Path) -> tuple[Family | None, list[SpecProblem]]:
    """The robot's family (its state schema), or None with the problem noted, and what the ``[sim]`` section
    names that the robot or its family does not have.  A robot given as a file (``robot = "arm.toml"``) is
    found like a template (from ``robot_file``, the task file holding the key) and stored as an absolute path."""
    sim = spec.sim
    problems: list[SpecProblem] = []
    if sim.robot.endswith(".toml"):
        found = find_file(sim.robot, robot_file)
        if found is None:
            return None, [SpecProblem(("sim", "robot"), f"robot file {sim.robot!r} not found")]
        sim.robot = str(found)
    try:
        robot = resolve_robot(sim.robot)
        schema = schema_for(sim.robot)
    except (FileNotFoundError, FamilyFileError, ValueError, KeyError, RuntimeError) as exc:
        return None, [SpecProblem(("sim", "robot"), str(exc))]
    joints = set(robot.joint_names) | set(robot.joint_groups)
    for key in sim.init.default_joint_pos:
        if key not in joints:
            problems.append(SpecProblem(("sim", "init", "default_joint_pos", key), f"robot {robot.name!r} has no "
                                        f"joint or joint group {key!r}{close_match(key, joints)}"))
    for name in sim.entities:
        if name not in schema.entities:
            problems.append(SpecProblem(("sim", "entities", name), f"the {schema.name} family has no entity "
                                        f"{name!r} (entities: {', '.join(schema.entities) or 'none'})"))
    built = robot.mjcf is not None or bool(robot.parts)  # the robots whose scene takes objects
    for name in sim.objects if not built else ():
        problems.append(SpecProblem(("sim", "objects", name), f"robot {robot.name!r} is built from its "
                                    "description: objects go into the scene of a robot given as robot.mjcf or "
                                    "[[part]] tables"))
    parts = [p.name for p in robot.parts]
    for name in sim.parts:
        if name not in parts:
            problems.append(SpecProblem(("sim", "parts", name), f"robot {robot.name!r} has no part {name!r} "
                                        f"(parts: {', '.join(parts) or 'none'})"))
    if schema.base == "fixed":  # the switches (their parameters alone switch nothing on)
        for name in ("friction", "restitution", "added_mass", "mass_scale", "push_interval_s", "air_start_fraction"):
            if getattr(sim.randomization, name) not in (None, 0.0):
                problems.append(SpecProblem(("sim", "randomization", name), f"the {schema.name} family has a "
                                            "fixed base: domain randomisation and pushes are for floating-base "
                                            "robots"))
    for name, needs in TERMINATION_READS.items():  # base_contact (on by default) applies where the family has it
        value = getattr(sim.termination, name)
        if name != "base_contact" and value is not None and needs not in schema:
            problems.append(SpecProblem(("sim", "termination", name), f"the {schema.name} family has no "
                                        f"{needs!r} to end an episode on"))
    return schema, problems


def reads_problems(loc: tuple[Any, ...], what: str, requires: Iterable[str], family: Family | None,
                   spec: TaskSpec) -> list[SpecProblem]:
    """What a reward term or metric (``what``) reads that the family's state, or the task's objects, lack."""
    if family is None:
        return []
    requires = tuple(requires)
    missing = [n for n in requires if n not in family]
    out = [SpecProblem(loc, f"{what} reads {', '.join(missing)}, which the {family.name} family's state does not "
                       "have")] if missing else []
    return out + [p for n in requires if n in family for p in scene_problems(loc, family[n], spec)]


def scene_problems(loc: tuple[Any, ...], var: StateVar, spec: TaskSpec) -> list[SpecProblem]:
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
    return [SpecProblem(loc, f"{var.name} reads {'; '.join(out)}")] if out else []


def problems(spec: TaskSpec, family: Family | None) -> list[SpecProblem]:
    """The state variables the observations, the LLM and the predictor name: in the family, the objects they
    read in the task, the predictor's components in range.  Nothing is checked without a family."""
    if family is None:
        return []
    named: list[tuple[tuple[Any, ...], str]] = [(("observation", "policy", t.name), t.name)
                                                for t in spec.observation.policy]
    named += [(("observation", "critic", t.name), t.name) for t in spec.observation.critic or []]
    named += [(("state", "llm", v.name), v.name) for v in spec.state.llm]
    named += [(("state", "predictor", n), n) for n in spec.state.predictor]
    named += [(("state", "predictor_components", n), n) for n in spec.state.predictor_components]
    out = [SpecProblem(loc, f"unknown state variable {name!r} for the {family.name} family"
                       f"{close_match(name, family)}") for loc, name in named if name not in family]
    out += [p for loc, name in named if name in family for p in scene_problems(loc, family[name], spec)]
    for name, comps in spec.state.predictor_components.items():
        if name not in family:
            continue  # reported above
        size = family[name].size
        bad = [c for c in comps if not 0 <= c < size]
        if bad:
            out.append(SpecProblem(("state", "predictor_components", name), f"component {bad[0]} out of range "
                                   f"0..{size - 1}"))
    return out
