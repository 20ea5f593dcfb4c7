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
from typing import Any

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
    from lapp_backends.robots import family_of, resolve_robot

    return family_of(resolve_robot(robot))
