"""Robot descriptions: one simulator-neutral TOML per robot, loaded into typed dataclasses.

Each backend builds its own model (MJCF, URDF, ...) from these; nothing here imports a simulator.
Conventions: SI units, radians, positions relative to the parent body, quaternions w x y z.

Every robot belongs to a family (``[robot] family``, "legged" when not given) whose state schema is the
file ``<family>.family.toml`` next to the robot description, else the built-in one here.  A robot may
instead give its bodies as a MuJoCo model (``mjcf = "arm.xml"``, next to it) and list the joints lapp
actuates as ``[[joint]]`` tables, or compose copies of a packaged model as ``[[part]]`` tables (``[model]``
names the package folder; the Shadow Hands); only the MuJoCo backend builds such robots.
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

ROBOTS_DIR = Path(__file__).resolve().parent
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True)
class ContactParams:
    friction: tuple[float, float, float]  # sliding, torsional, rolling
    condim: int
    margin: float
    solref: tuple[float, float]  # time constant s, damping ratio
    solimp: tuple[float, float, float]
    priority: int


@dataclass(frozen=True)
class Geom:
    name: str  # given in the file (feet), else "<body>_geom<i>"
    type: str  # "box" | "cylinder" | "sphere"
    size: tuple[float, ...]  # box: half-extents; cylinder: radius, half-length (local z); sphere: radius
    pos: Vec3
    quat: Quat
    contact: ContactParams
    is_foot: bool


@dataclass(frozen=True)
class Joint:
    name: str
    type: str  # "free" | "hinge" | "slide"
    axis: Vec3 = (0.0, 0.0, 1.0)
    range: tuple[float, float] | None = None
    torque_limit: float | None = None
    damping: float = 0.0
    armature: float = 0.0
    frictionloss: float = 0.0


@dataclass(frozen=True)
class PartModel:
    """A MuJoCo model shipped inside an installed Python package, copied once per ``[[part]]``."""

    package: str  # import name, located without importing it
    folder: str  # inside the package: robot.xml, shared.xml, shared_asset.xml
    root: str  # the body each copy is attached by
    strip: str = ""  # name prefix of the packaged model, dropped from every name


@dataclass(frozen=True)
class Part:
    name: str  # prefix of every name of this copy: "right/FFJ3"
    pos: Vec3
    euler: Vec3  # extra rotation of the copy, rad (x y z, intrinsic), over the packaged root's own


@dataclass(frozen=True)
class Mount:
    """Slide joints lapp adds above each part's root (its own position actuators drive them)."""

    axes: tuple[str, ...]  # of "x", "y", "z", world axes
    range: tuple[float, float]  # m from the part's pose
    torque_limit: float  # N


@dataclass(frozen=True)
class Body:
    name: str
    parent: str
    pos: Vec3
    mass: float
    inertial_pos: Vec3
    inertial_quat: Quat
    inertia: Vec3  # principal moments, in the frame given by inertial_quat
    joint: Joint | None  # None: welded to the parent
    geoms: tuple[Geom, ...]
    quat: Quat = (1.0, 0.0, 0.0, 0.0)  # orientation relative to the parent


@dataclass(frozen=True)
class Robot:
    name: str
    base: str
    default_joint_pos: dict[str, float]
    family: str = "legged"
    # the legged family's parts: foot geom names (FL FR RL RR, spheres in the calves), hip/thigh/calf bodies
    feet: tuple[str, ...] = ()
    hips: tuple[str, ...] = ()
    thighs: tuple[str, ...] = ()
    calves: tuple[str, ...] = ()
    base_height: float = 0.0
    target_base_height: float = 0.0
    bodies: tuple[Body, ...] = ()  # tree order: a parent comes before its children
    foot_contact: ContactParams | None = None
    body_contact: ContactParams | None = None
    mjcf: Path | None = None  # the bodies as a MuJoCo model file instead of ``bodies``
    joints: tuple[Joint, ...] = ()  # with ``mjcf``: the joints lapp actuates, in action order
    joint_groups: dict[str, tuple[str, ...]] = field(default_factory=dict)  # names a task may set a pose by
    model: PartModel | None = None  # with ``parts``: the packaged model each part copies
    parts: tuple[Part, ...] = ()
    mount: Mount | None = None
    source: Path = field(default=Path(), compare=False)

    @property
    def actuated_joints(self) -> tuple[Joint, ...]:
        if self.mjcf is not None or self.parts:
            return self.joints
        return tuple(b.joint for b in self.bodies if b.joint is not None and b.joint.type == "hinge")

    @property
    def groups(self) -> dict[str, tuple[str, ...]]:
        """Label groups a family file's shapes and labels may name: its joints and its feet, short names."""
        return {"joints": tuple(j.removesuffix("_joint") for j in self.joint_names),
                "feet": tuple(f.removesuffix("_foot") for f in self.feet)}

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.actuated_joints)

    @property
    def total_mass(self) -> float:
        return sum(b.mass for b in self.bodies)

    def body(self, name: str) -> Body:
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(f"robot {self.name!r} has no body {name!r}")

    def geom(self, name: str) -> Geom:
        for b in self.bodies:
            for g in b.geoms:
                if g.name == name:
                    return g
        raise KeyError(f"robot {self.name!r} has no geom {name!r}")

    def foot_radius(self, foot: str) -> float:
        return self.geom(foot).size[0]

    def non_foot_geoms(self, body: str) -> tuple[str, ...]:
        return tuple(g.name for g in self.body(body).geoms if not g.is_foot)


def _tuple(value: Any, n: int, what: str) -> Any:  # Any: the callers know n
    out = tuple(float(v) for v in value)
    if len(out) != n:
        raise ValueError(f"{what}: expected {n} numbers, got {len(out)}")
    return out


def _contact(table: dict[str, Any]) -> ContactParams:
    return ContactParams(
        friction=_tuple(table["friction"], 3, "friction"),
        condim=int(table["condim"]), margin=float(table["margin"]),
        solref=_tuple(table["solref"], 2, "solref"),
        solimp=_tuple(table["solimp"], 3, "solimp"),
        priority=int(table["priority"]))


def _joint(table: dict[str, Any] | None, defaults: dict[str, Any]) -> Joint | None:
    if table is None:
        return None
    if table.get("type") == "free":
        return Joint(name=table["name"], type="free")
    return Joint(
        name=table["name"], type="hinge", axis=_tuple(table["axis"], 3, "axis"),
        range=_tuple(table["range"], 2, "range"),
        torque_limit=float(table["torque_limit"]),
        damping=float(table.get("damping", defaults["damping"])),
        armature=float(table.get("armature", defaults["armature"])),
        frictionloss=float(table.get("frictionloss", defaults["frictionloss"])))


def builtin_robots() -> list[str]:
    return sorted(p.stem for p in ROBOTS_DIR.glob("*.toml") if not p.name.endswith(".family.toml"))


def load_robot(name_or_path: str | Path = "go2") -> Robot:
    """Load ``backends/robots/<name>.toml`` (or a path to such a file)."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = ROBOTS_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        raise FileNotFoundError(f"no robot description {path}; built-in robots: {', '.join(builtin_robots())}")
    data = tomllib.loads(path.read_text(encoding="utf-8"))
    head = data["robot"]
    if "mjcf" in head:
        return _mjcf_robot(path, head, data)
    if "part" in data:
        return _parts_robot(path, head, data)
    contacts = {kind: _contact(table) for kind, table in data["contact"].items()}
    bodies = []
    seen = {"world"}
    for b in data["body"]:
        if b["parent"] not in seen:
            raise ValueError(f"{path.name}: body {b['name']!r} comes before its parent {b['parent']!r}")
        seen.add(b["name"])
        geoms = tuple(
            Geom(name=g.get("name", f"{b['name']}_geom{i}"), type=g["type"], size=tuple(float(s) for s in g["size"]),
                 pos=_tuple(g.get("pos", (0, 0, 0)), 3, "pos"),
                 quat=_tuple(g.get("quat", (1, 0, 0, 0)), 4, "quat"),
                 contact=contacts[g.get("contact", "body")], is_foot=g.get("contact") == "foot")
            for i, g in enumerate(b.get("geoms", [])))
        bodies.append(Body(
            name=b["name"], parent=b["parent"], pos=_tuple(b["pos"], 3, "pos"),
            mass=float(b["mass"]),
            inertial_pos=_tuple(b.get("inertial_pos", (0, 0, 0)), 3, "inertial_pos"),
            inertial_quat=_tuple(b.get("inertial_quat", (1, 0, 0, 0)), 4, "inertial_quat"),
            inertia=_tuple(b.get("inertia", (0, 0, 0)), 3, "inertia"),
            joint=_joint(b.get("joint"), data["joint_defaults"]), geoms=geoms,
            quat=_tuple(b.get("quat", (1, 0, 0, 0)), 4, "quat")))
    robot = Robot(
        name=head["name"], base=head["base"], family=head.get("family", "legged"), feet=tuple(head["feet"]),
        hips=tuple(head["hips"]),
        thighs=tuple(head["thighs"]), calves=tuple(head["calves"]), base_height=float(head["base_height"]),
        target_base_height=float(head["target_base_height"]),
        default_joint_pos={k: float(v) for k, v in head["default_joint_pos"].items()},
        bodies=tuple(bodies), foot_contact=contacts["foot"], body_contact=contacts["body"],
        joint_groups=_joint_groups(head, path), source=path)
    for foot in robot.feet:
        if not robot.geom(foot).is_foot:
            raise ValueError(f"{path.name}: foot {foot!r} is not a geom with contact = \"foot\"")
    return _check_joints(robot, path)


def _joint_groups(head: dict[str, Any], path: Path) -> dict[str, tuple[str, ...]]:
    return {g: tuple(joints) for g, joints in head.get("joint_groups", {}).items()}


def _check_joints(robot: Robot, path: Path) -> Robot:
    missing = set(robot.joint_names) ^ set(robot.default_joint_pos)
    if missing:
        raise ValueError(f"{path.name}: default_joint_pos and the joints disagree on {sorted(missing)}")
    for group, joints in robot.joint_groups.items():
        unknown = [j for j in joints if j not in robot.joint_names]
        if unknown:
            raise ValueError(f"{path.name}: joint group {group!r} names unknown joints {unknown}")
    return robot


def default_joint_angles(robot: Robot, overrides: dict[str, float]) -> dict[str, float]:
    """The robot's default joint angles with a task's overrides: joint groups first, then single joints."""
    pose = dict(robot.default_joint_pos)
    for key, value in overrides.items():
        for joint in robot.joint_groups.get(key, ()):
            pose[joint] = value
    for key, value in overrides.items():
        if key in pose and key not in robot.joint_groups:
            pose[key] = value
    return pose


def _mjcf_robot(path: Path, head: dict[str, Any], data: dict[str, Any]) -> Robot:
    """A robot whose bodies are a MuJoCo model next to its description; ``[[joint]]`` lists what lapp drives."""
    mjcf = path.parent / head["mjcf"]
    if not mjcf.is_file():
        raise FileNotFoundError(f"{path.name}: robot.mjcf {head['mjcf']!r} not found next to it")
    defaults = {"damping": 0.0, "armature": 0.0, "frictionloss": 0.0, **data.get("joint_defaults", {})}
    joints = tuple(_joint({"axis": (0, 0, 1), **j}, defaults) for j in data.get("joint", []))
    if not joints:
        raise ValueError(f"{path.name}: a robot given as robot.mjcf lists its actuated joints as [[joint]] tables")
    robot = Robot(name=head["name"], base=head.get("base", "world"), family=head.get("family", "legged"),
                  default_joint_pos={k: float(v) for k, v in head.get("default_joint_pos", {}).items()},
                  mjcf=mjcf, joints=joints, joint_groups=_joint_groups(head, path), source=path)
    return _check_joints(robot, path)


def _parts_robot(path: Path, head: dict[str, Any], data: dict[str, Any]) -> Robot:
    """Copies of a packaged model (``[[part]]``), each with the ``[[joint]]`` list and a sliding ``[mount]``.
    Joint names are ``PART/NAME`` (``PART/mount_x`` for the mounts); the action order is every part's
    joints, part by part, then every part's mount axes."""
    try:
        m = data["model"]
        model = PartModel(str(m["package"]), str(m["folder"]), str(m["root"]), str(m.get("strip", "")))
        parts = tuple(Part(str(p["name"]), _tuple(p.get("pos", (0, 0, 0)), 3, "pos"),
                           _tuple(p.get("euler", (0, 0, 0)), 3, "euler")) for p in data["part"])
        mount = None
        if "mount" in data:
            t = data["mount"]
            mount = Mount(tuple(str(a) for a in t["axes"]), _tuple(t["range"], 2, "range"),
                          float(t["torque_limit"]))
        own = [(str(j["name"]), _tuple(j["range"], 2, "range")) for j in data["joint"]]
    except KeyError as exc:
        raise ValueError(f"{path.name}: a robot of [[part]] tables needs [model] package/folder/root, each part's "
                         f"name and [[joint]] name/range (missing {exc.args[0]!r})") from None
    if mount is not None and not set(mount.axes) <= {"x", "y", "z"}:
        raise ValueError(f"{path.name}: mount.axes are of x, y, z, not {list(mount.axes)}")
    joints = [Joint(f"{p.name}/{name}", "hinge", range=rng) for p in parts for name, rng in own]
    if mount is not None:
        axis = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
        joints += [Joint(f"{p.name}/mount_{a}", "slide", axis=axis[a], range=mount.range,
                         torque_limit=mount.torque_limit) for p in parts for a in mount.axes]
    given = {str(k): float(v) for k, v in head.get("default_joint_pos", {}).items()}
    default = {j.name: given.get(j.name, given.get(j.name.partition("/")[2],
                                                   min(max(0.0, j.range[0]), j.range[1])))  # type: ignore[index]
               for j in joints}
    groups = {g: tuple(f"{p.name}/{j}" for p in parts for j in names)
              for g, names in head.get("joint_groups", {}).items()}
    robot = Robot(name=str(head["name"]), base="world", family=str(head.get("family", "legged")),
                  default_joint_pos=default, joints=tuple(joints), joint_groups=groups, model=model, parts=parts,
                  mount=mount, source=path)
    return _check_joints(robot, path)


@functools.lru_cache(maxsize=32)
def resolve_robot(name: str) -> Robot:
    """A ``[sim] robot`` value: a built-in name, a path to a robot file, or ``menagerie:<name>``; read once
    per process (the backend, the task loader and the state schema all ask for it)."""
    if name.startswith("menagerie:"):
        from lapp_backends.robots.menagerie import load_menagerie_robot  # why: it imports mujoco to read the model

        return load_menagerie_robot(name.partition(":")[2])
    return load_robot(name)


def family_file(robot: Robot) -> Path:
    """``<family>.family.toml`` next to the robot's description, else the built-in one."""
    name = f"{robot.family}.family.toml"
    for folder in (robot.source.parent if robot.source != Path() else None, ROBOTS_DIR):
        if folder is not None and (folder / name).is_file():
            return folder / name
    known = sorted(p.name.removesuffix(".family.toml") for p in ROBOTS_DIR.glob("*.family.toml"))
    raise FileNotFoundError(f"robot {robot.name!r}: no family file {name} next to {robot.source.name or 'it'} "
                            f"(built-in families: {', '.join(known)})")


__all__ = ["Body", "ContactParams", "Geom", "Joint", "Mount", "Part", "PartModel", "Robot", "family_file",
           "load_robot",
           "resolve_robot"]
