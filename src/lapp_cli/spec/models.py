"""Pydantic models of a task TOML.  Defaults are the paper's (see docs/method.md in the shared notes).

Every model forbids unknown keys, so a misspelt key is an error that names the key (and a close match).
Every field has a description (``lapp tasks schema`` prints them with types and defaults).

List-shaped sections (criteria, LLM/predictor state, observation terms) are named tables in TOML, so that a
file extending another changes one entry; in memory they are the ordered lists the consumers iterate.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, field_validator, model_validator
from pydantic_core import PydanticCustomError

Range = tuple[float, float]

# --- named tables ---------------------------------------------------------------------------------------
# List-shaped sections are written as tables keyed by name, so that a file extending another changes,
# adds or drops one entry:  [teacher.criteria.upright] weight = 2.0, order = 10.  In Python (and in memory)
# they are ordered lists; TOML tables become lists here (sorted by ``order``) and lists become tables
# again in ``loader.resolved_dict``.  The loader checks the table keys below (with the file holding each).

NAMED_TABLES: dict[str, str] = {  # dotted section -> what the table key names
    "teacher.criteria": "criterion",
    "state.llm": "state variable",
    "state.predictor": "state variable",
    "observation.policy": "state variable",
    "observation.critic": "state variable",
}
TABLE_KEYS: dict[str, str] = {  # keys every named-table entry takes besides its own fields
    "order": "position in the list: entries are listed by ascending order, which must be unique in the "
             "section (integer; required)",
    "enabled": "false drops the entry, e.g. one that an extended file gives (default true)",
}
EXAMPLES: dict[str, str] = {  # for the migration message from the old list syntax
    "teacher.criteria": '[teacher.criteria.upright] metric = "upright", weight = 2.0, order = 10',
    "state.llm": "[state.llm] base_lin_vel = { decimals = 2, order = 20 }",
    "state.predictor": "[state.predictor] base_lin_vel = { order = 20 }",
    "observation.policy": "[observation.policy] base_ang_vel = { scale = 0.25, noise = 0.2, order = 20 }",
    "observation.critic": "[observation.critic] base_lin_vel = { scale = 2.0, order = 10 }",
}


def _is_order(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def table_entries(table: dict[str, Any]) -> list[tuple[str, Any]]:
    """``(name, entry)`` of a named-table section in list order: disabled entries left out, the rest by
    ``order`` (an entry without a valid order last, by name; the loader reports it)."""
    kept = [(name, entry) for name, entry in table.items()
            if not (isinstance(entry, dict) and entry.get("enabled", True) is False)]

    def key(item: tuple[str, Any]) -> tuple[int, int, str]:
        order = item[1].get("order") if isinstance(item[1], dict) else None
        return (0, order, item[0]) if _is_order(order) else (1, 0, item[0])

    return sorted(kept, key=key)


def _from_tables(value: Any) -> Any:
    """Named tables -> the list of entries (each with its ``name``); a list passes through."""
    if not isinstance(value, dict):
        return value
    return [{**{k: v for k, v in entry.items() if k not in TABLE_KEYS}, "name": name}
            if isinstance(entry, dict) else entry for name, entry in table_entries(value)]


def _names_from_tables(value: Any) -> Any:
    """``[state.predictor] name = { order = N }`` -> the list of names; a list passes through."""
    return [name for name, _ in table_entries(value)] if isinstance(value, dict) else value


def _unique_names(entries: list[Any]) -> list[Any]:
    names = [e if isinstance(e, str) else e.name for e in entries]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"more than one entry named {twice[0]!r}")
    return entries



class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class Bound(Strict):
    """A metric's bound: a sweep's [eval.criterion] and a zoo card's claims."""
    min: float | None = Field(None, description="holds when the metric's mean >= min")
    max: float | None = Field(None, description="holds when the metric's mean <= max")

    @model_validator(mode="after")
    def _bounded(self) -> Bound:
        if self.min is None and self.max is None:
            raise ValueError("give min, max or both")
        return self

    def holds(self, value: float) -> bool:
        return (self.min is None or value >= self.min) and (self.max is None or value <= self.max)


def _ordered(value: Range) -> Range:
    if value[0] > value[1]:
        raise ValueError(f"range low {value[0]} is above high {value[1]}")
    return value


class TaskInfo(Strict):
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$", description="task name (runs/<name>/...)")
    description: str = Field("", description="one line shown by `lapp tasks list`")
    extends: str | None = Field(None, description="task file (next to this one) that this file changes; "
                                "tables merge key by key, this file wins")
    replace: list[str] = Field(
        default_factory=list,
        description="dotted keys this file replaces instead of merging into the extended file (e.g. 'reward')")
    plugins: list[str] = Field(default_factory=list, description="Python files (next to this task file) that "
                               "register reward terms, metrics, labellers or pair selectors for this task")
    profile: Literal["lapp", "paper"] = Field(
        "lapp", description="'paper' sets every paper-exact choice over the task files (window attention, 8 "
        "heads, inline refit, adaptive-criteria prompts, the appendix's contact thresholds; `lapp train "
        "--paper`); --set still wins; 'lapp' = the task files as they are (docs/fidelity.md)")


class SolverSpec(Strict):
    cone: Literal["pyramidal", "elliptic"] = Field("pyramidal", description="MuJoCo friction cone")
    impratio: float = Field(10.0, ge=1.0, description="friction-to-normal impedance ratio; 10 keeps a "
                            "loaded foot from creeping (1 lets it slide ~3 cm/s at 0.9 mu N) at no extra cost")
    iterations: int = Field(4, ge=1, le=1000, description="solver iterations per physics step")
    ls_iterations: int = Field(8, ge=1, le=1000, description="line-search iterations per solver iteration")
    nthread: int = Field(0, ge=0, description="0 = one thread per available core")


class ControlSpec(Strict):
    action_scale: float = Field(0.25, gt=0, description="joint target = default + action_scale * action, rad")
    kp: float = Field(20.0, ge=0, description="PD stiffness, N m/rad")
    kd: float = Field(0.5, ge=0, description="PD damping, N m s/rad")
    clip_actions: float = Field(100.0, gt=0, description="actions are clipped to [-clip, clip]")
    soft_joint_limit: float = Field(0.9, gt=0, le=1, description="share of each joint range, about its "
                                    "middle, inside which joint_limit_violation is 0")


class TerrainSpec(Strict):
    type: Literal["plane", "stairs", "obstacles", "slope", "wave"] = Field("plane", description="terrain kind")
    tile_size: float = Field(8.0, gt=0, description="side of one square terrain tile, m")
    rows: int = Field(4, ge=1, le=64, description="terrain tiles along x")
    cols: int = Field(4, ge=1, le=64, description="terrain tiles along y")
    difficulty: float = Field(0.5, ge=0, le=1, description="0 = easiest, 1 = hardest; scales the parameters")
    step_height: float = Field(0.1, ge=0, le=0.5, description="stairs: riser height at difficulty 1, m")
    step_width: float = Field(0.31, gt=0, le=2.0, description="stairs: tread depth, m")
    slope: float = Field(0.3, ge=0, le=1.0, description="slope: rise over run at difficulty 1")
    obstacle_height: float = Field(0.1, ge=0, le=0.5, description="obstacles: max block height at difficulty 1, m")
    obstacle_size: Range = Field((0.4, 1.2), description="obstacles: block side range, m")
    num_obstacles: int = Field(20, ge=0, le=500, description="obstacles per tile")
    amplitude: float = Field(0.1, ge=0, le=1.0, description="wave: height amplitude at difficulty 1, m")
    wavelength: float = Field(2.0, gt=0, description="wave: wavelength, m")
    friction: float = Field(1.0, ge=0, description="ground friction coefficient")
    restitution: float = Field(0.0, ge=0, le=1, description="ground restitution (bounciness)")

    _check_size = field_validator("obstacle_size")(_ordered)


class RandomizationSpec(Strict):
    friction: Range | None = Field(None, description="range of ground/foot friction; None = off")
    restitution: Range | None = Field(None, description="range of ground restitution; None = off")
    added_mass: Range | None = Field(None, description="kg added to the base; None = off")
    mass_scale: Range | None = Field(None, description="scale of every body's mass; None = off")
    push_interval_s: float | None = Field(None, gt=0, description="seconds between random pushes; None = off")
    push_vel: float = Field(1.0, ge=0, description="max horizontal velocity kick, m/s")
    air_start_fraction: float = Field(0.0, ge=0, le=1, description="share of episodes that start in the air")
    air_start_height: Range = Field((0.5, 1.0), description="base height of an air start, m")
    air_start_pitch: Range = Field((-0.5, 0.5), description="base pitch of an air start, rad")

    _check = field_validator("friction", "restitution", "added_mass", "mass_scale", "air_start_height",
                             "air_start_pitch")(lambda v: v if v is None else _ordered(v))


class CommandSpec(Strict):
    lin_vel_x: Range = Field((0.0, 2.2), description="forward velocity command range, m/s")
    lin_vel_y: Range = Field((0.0, 0.0), description="sideways velocity command range, m/s")
    ang_vel_yaw: Range = Field((0.0, 0.0), description="yaw rate command range, rad/s")
    resample_s: float = Field(10.0, gt=0, description="seconds between command resamples")
    enabled: bool = Field(True, description="false = no velocity command (commands are zero)")

    _check = field_validator("lin_vel_x", "lin_vel_y", "ang_vel_yaw")(_ordered)


# the state variable each termination condition reads: a condition applies where the robot's family has it
TERMINATION_READS = {"base_contact": "base_contact", "max_roll": "base_rpy", "max_pitch": "base_rpy",
                     "min_base_height": "base_height", "min_object_height": "object_pos"}


class TerminationSpec(Strict):
    base_contact: bool = Field(True, description="end the episode when the base touches the ground")
    max_roll: float | None = Field(None, gt=0, description="rad; None = no limit")
    max_pitch: float | None = Field(None, gt=0, description="rad; None = no limit")
    min_base_height: float | None = Field(None, description="m above terrain; None = no limit")
    min_object_height: float | None = Field(None, description="end the episode when the object (a "
                                            "manipulation task's) falls below this world height, m; None = never")


class InitSpec(Strict):
    base_height: float = Field(0.42, gt=0, description="base height at reset, m")
    joint_pos_scale: Range = Field((0.5, 1.5), description="reset joints to default x U(range), clipped "
                                   "to the joint limits")
    base_vel: float = Field(0.5, ge=0, description="reset base linear and angular velocity U(-v, v) each")
    default_joint_pos: dict[str, float] = Field(
        default_factory=dict,
        description="default joint angles, rad, over the robot description's: keys are the robot's joint "
                    "groups (the Go2's: hip_left, hip_right, thigh_front, thigh_rear, calf) or joint names")

    _check_scale = field_validator("joint_pos_scale")(_ordered)


class ContactSpec(Strict):
    foot_force: float = Field(1.0, ge=0, description="a foot touches the ground above this force, N")
    foot_contact: Literal["norm", "vertical"] = Field("norm", description="which force: its norm (any "
                                                      "direction) or its vertical component (the paper's code)")
    body_force: float = Field(1.0, ge=0, description="the base or a hip touches the ground above this force "
                              "(norm), N")
    collision_force: float = Field(0.1, ge=0, description="a thigh or calf collision counts above this force "
                                   "(norm), N; the paper's code uses 0.13")


class EntitySpec(Strict):
    low: tuple[float, float, float] = Field(description="lower corner of the box the entity is drawn in, m")
    high: tuple[float, float, float] = Field(description="upper corner, m")


Vec3 = tuple[float, float, float]


class ObjectGeom(Strict):
    type: Literal["box", "sphere", "capsule", "cylinder", "ellipsoid"] = Field(description="MuJoCo geom type")
    size: list[float] = Field(min_length=1, max_length=3, description="MuJoCo geom size (half-extents, radius, "
                              "radius and half-length), m")
    pos: Vec3 = Field((0.0, 0.0, 0.0), description="position in the object's frame, m")
    euler: Vec3 = Field((0.0, 0.0, 0.0), description="orientation in the object's frame (x y z), rad")
    density: float = Field(500.0, gt=0, description="kg/m^3; the mass and inertia follow from the shape")
    rgba: tuple[float, float, float, float] = Field((0.85, 0.55, 0.25, 1.0), description="colour")


class ObjectSpec(Strict):
    geoms: list[ObjectGeom] = Field(min_length=1, description="the object's shape: one or more geoms")
    sites: dict[str, Vec3] = Field(default_factory=dict, description="named points on the object (its frame), "
                                   "read by the state as 'OBJECT:NAME'; 'OBJECT:center' is its origin")
    pos: Vec3 = Field(description="position of the object at reset (centre of the spawn box), world, m")
    spread: Vec3 = Field((0.0, 0.0, 0.0), description="half-widths of the spawn box, m")
    euler: Vec3 = Field((0.0, 0.0, 0.0), description="orientation at reset: a tilt about x then y, then a "
                        "yaw about the world z, rad")
    yaw_spread: float = Field(0.0, ge=0, description="reset yaw drawn in +-yaw_spread about euler's, rad")
    fixed: bool = Field(False, description="welded to the world (a table) instead of free")
    friction: float = Field(1.0, gt=0, description="sliding friction of its geoms")


class PartPose(Strict):
    pos: Vec3 | None = Field(None, description="where this copy's mount sits, world, m; None = the robot's")
    euler: Vec3 | None = Field(None, description="its extra rotation (x y z), rad; None = the robot's")


class SimSpec(Strict):
    backend: str = Field("mujoco", description="simulator: mujoco, pybullet or an installed lapp.simulators one")
    robot: str = Field("go2", description="robot description: a built-in name (go2), a robot file (my_arm.toml, "
                       "found like a prompt template) or menagerie:NAME")
    num_envs: int = Field(512, ge=1, le=65536, description="parallel environments")
    dt: float = Field(0.005, gt=0, le=0.05, description="physics time step, s")
    decimation: int = Field(4, ge=1, le=100, description="physics steps per policy step")
    episode_length_s: float = Field(20.0, gt=0, description="episode time limit, s")
    seed: int = Field(0, ge=0, le=2**32 - 1, description="seed of the simulator, PPO and the teacher")
    solver: SolverSpec = Field(default_factory=SolverSpec, description="physics solver")
    control: ControlSpec = Field(default_factory=ControlSpec, description="PD joint control")
    terrain: TerrainSpec = Field(default_factory=TerrainSpec, description="terrain")
    randomization: RandomizationSpec = Field(default_factory=RandomizationSpec, description="domain randomisation")
    commands: CommandSpec = Field(default_factory=CommandSpec, description="velocity command")
    termination: TerminationSpec = Field(default_factory=TerminationSpec, description="episode terminations")
    init: InitSpec = Field(default_factory=InitSpec, description="reset state")
    contact: ContactSpec = Field(default_factory=ContactSpec, description="contact thresholds of the named state")
    warp_device: str = Field("auto", pattern=r"^(auto|cpu|cuda(:\d+)?)$", description="the device the warp "
                             "backend steps on: auto (CUDA when warp sees one), cpu, cuda or cuda:N")
    warp_graph: bool = Field(True, description="the warp backend records a policy step's physics (decimation "
                             "warp steps, then the position and velocity stages) once as a graph and replays it: "
                             "one launch per step instead of one per kernel")
    entities: dict[str, EntitySpec] = Field(default_factory=dict, description="where the robot family's scene "
                                            "entities (goals) are placed at reset, replacing the family's box")
    objects: dict[str, ObjectSpec] = Field(default_factory=dict, description="rigid objects added to the scene "
                                           "of a robot built by the MuJoCo backend from a model (robot.mjcf or "
                                           "[[part]] tables): [sim.objects.NAME]")
    parts: dict[str, PartPose] = Field(default_factory=dict, description="poses of a robot's [[part]] copies "
                                       "(the Shadow Hands'), over the robot description's: [sim.parts.NAME]")

    @property
    def policy_dt(self) -> float:
        return self.dt * self.decimation


class ObsTerm(Strict):
    name: str = Field(description="state variable (the table key)")
    scale: float = Field(1.0, description="the term enters the observation multiplied by this")
    noise: float = Field(0.0, ge=0, description="half-width of uniform noise added before scaling")


ObsTerms = Annotated[list[ObsTerm], BeforeValidator(_from_tables), AfterValidator(_unique_names)]


def _default_obs() -> list[ObsTerm]:
    return [ObsTerm(name="base_lin_vel", scale=2.0), ObsTerm(name="base_ang_vel", scale=0.25),
            ObsTerm(name="projected_gravity"), ObsTerm(name="command", scale=2.0),
            ObsTerm(name="joint_pos_rel"), ObsTerm(name="joint_vel", scale=0.05),
            ObsTerm(name="actions")]


class ObservationSpec(Strict):
    policy: ObsTerms = Field(default_factory=_default_obs, description="policy observation terms: "
                             "[observation.policy.NAME] tables, concatenated by order")
    critic: ObsTerms | None = Field(None, description="critic observation terms, as policy; "
                                    "None = same as the policy (no privileged obs)")


class RewardTermSpec(BaseModel):
    """``name = {weight = w, param = value, ...}``; the parameters are checked against the term registry."""

    model_config = ConfigDict(extra="allow")
    weight: float = Field(description="r_E += weight * term, per policy step; other keys are the term's "
                          "parameters")

    @property
    def params(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


class LlmVar(Strict):
    name: str = Field(description="state variable (the table key)")
    decimals: int = Field(2, ge=0, le=6, description="decimals shown to the LLM")
    label: str | None = Field(None, description="name shown to the LLM; default = the state name")


LlmVars = Annotated[list[LlmVar], BeforeValidator(_from_tables), AfterValidator(_unique_names)]
Names = Annotated[list[str], BeforeValidator(_names_from_tables), AfterValidator(_unique_names)]


def _default_llm_vars() -> list[LlmVar]:
    return [LlmVar(name="command", decimals=1), LlmVar(name="base_lin_vel", decimals=2),
            LlmVar(name="base_ang_vel", decimals=2), LlmVar(name="base_height", decimals=2),
            LlmVar(name="base_rpy", decimals=2), LlmVar(name="feet_contacts", decimals=0)]


class StateSpec(Strict):
    llm: LlmVars = Field(default_factory=_default_llm_vars, description="state the LLM sees, per segment "
                         "step: [state.llm.NAME] tables, listed by order")
    predictor: Names = Field(default_factory=lambda: ["command", "base_lin_vel", "base_ang_vel",
                                                      "base_height", "base_rpy", "feet_contacts"],
                             description="state the reward predictor sees: [state.predictor.NAME] tables "
                             "(only order and enabled), listed by order")
    predictor_components: dict[str, list[int]] = Field(
        default_factory=lambda: {"command": [0]},
        description="optional subset of components per predictor variable (e.g. command x only); "
        "ignored for a variable the predictor does not see")
    predictor_include_obs: bool = Field(False, description="the predictor also sees the policy observation")
    predictor_include_action: bool = Field(False, description="the predictor also sees the action")


class PromptSpec(Strict):
    template: str = Field("prompts/plane.md", description="prompt template (Markdown), next to the task, "
                          "one folder up, or in the cwd")
    criteria: Literal["staged", "adaptive"] = Field(
        "staged", description="'staged': the template spells out the stages of training (stand, then move, then "
        "gait); 'adaptive': the paper's style, the LLM decides which criteria matter at each stage itself "
        "(the template is adaptive_template)")
    adaptive_template: str | None = Field(None, description="template for criteria = 'adaptive'; None = the "
                                          "template's name with .adaptive before .md (prompts/plane.adaptive.md)")
    segment_length: int = Field(24, ge=2, le=1000, description="policy steps per segment")
    pairs_per_prompt: int = Field(5, ge=1, le=50, description="segment pairs in one prompt")
    serialization: Literal["compact", "verbose"] = Field("compact", description="how segments are written")
    pool_size: int = Field(20000, ge=2, description="full_process: segments kept in the reservoir of all seen")


class LlmSpec(Strict):
    labeller: str = Field("scripted", description="'scripted', 'replay:<labels file>', or a litellm model")
    api_base: str | None = Field(None, description="server URL (OpenAI-compatible or provider's)")
    api_key_env: str | None = Field(None, description="NAME of the environment variable holding the key")
    extra: dict[str, Any] = Field(default_factory=dict, description="extra provider parameters")
    samples: int = Field(15, ge=1, le=128, description="answers sampled per prompt (majority vote)")
    use_n: bool | None = Field(None, description="ask for n samples in one call; None = by provider")
    temperature: float = Field(1.0, ge=0, le=2, description="sampling temperature")
    max_tokens: int = Field(64, ge=1, description="longest answer, tokens")
    concurrency: int = Field(8, ge=1, le=256, description="requests in flight at once")
    timeout_s: float = Field(60.0, gt=0, description="per-request timeout, s")
    retries: int = Field(5, ge=0, le=50, description="retries of a failed request")
    backoff_initial_s: float = Field(1.0, gt=0, description="first retry wait (exponential, with jitter)")
    backoff_max_s: float = Field(60.0, gt=0, description="longest wait between retries, Retry-After included")
    max_cost_usd: float = Field(5.0, ge=0, description="LLM spending budget of a run, USD")
    on_budget: Literal["continue", "stop"] = Field("continue", description="when the budget is spent: "
                                                    "train on without labels, or checkpoint and stop")
    on_failure: Literal["continue", "stop"] = Field(
        "continue", description="after max_failed_rounds labelling rounds in a row without one usable label: "
        "'continue' trains on with the current predictor (and warns), 'stop' checkpoints and exits")
    max_failed_rounds: int = Field(3, ge=1, description="consecutive failed labelling rounds before the run "
                                   "warns (on_failure = 'continue') or stops (on_failure = 'stop')")
    price_input_per_mtok: float | None = Field(None, ge=0, description="USD per million input tokens; "
                                               "None = litellm's price list")
    price_output_per_mtok: float | None = Field(None, ge=0, description="USD per million output tokens; "
                                                "None = litellm's price list")
    cache: str = Field("~/.cache/lapp/llm", description="folder of cached LLM answers")
    scripted_agreement: bool = Field(True, description="log how often the LLM agrees with the scripted "
                                     "teacher (needs [teacher.criteria])")

    @field_validator("api_key_env")
    @classmethod
    def _looks_like_a_name(cls, v: str | None) -> str | None:
        if v is not None and not v.replace("_", "").isalnum():
            raise ValueError("must be the NAME of an environment variable (e.g. OPENAI_API_KEY), "
                             "never the key itself")
        if v is not None and (v.startswith("sk-") or len(v) > 64):
            raise ValueError("looks like an API key; put the key in the environment and name the variable")
        return v


class CriterionSpec(Strict):
    name: str = Field("", description="the table key; default = metric")
    metric: str = Field(description="segment metric (registry name); default = the table key")
    weight: float = Field(description="score += weight * metric; 0 drops the entry")
    params: dict[str, Any] = Field(default_factory=dict, description="the metric's parameters")
    gate: str | None = Field(None, description="metric that must be >= gate_min for this term to count")
    gate_min: float = Field(0.5, description="threshold of the gate metric")
    gate_params: dict[str, Any] = Field(default_factory=dict, description="the gate metric's parameters")
    gate_fallback: float = Field(0.0, description="metric value used while the gate is closed: 0 = the term "
                                 "does not count; a penalty's worst value makes failing the gate never pay")

    @model_validator(mode="before")
    @classmethod
    def _name_and_metric(cls, data: Any) -> Any:
        if isinstance(data, dict):
            data = dict(data)
            if "metric" not in data and isinstance(data.get("name"), str):
                data["metric"] = data["name"]
            if not data.get("name") and isinstance(data.get("metric"), str):
                data["name"] = data["metric"]
        return data


def _drop_zero_weights(criteria: list[CriterionSpec]) -> list[CriterionSpec]:
    return [c for c in criteria if c.weight != 0]


Criteria = Annotated[list[CriterionSpec], BeforeValidator(_from_tables), AfterValidator(_unique_names),
                     AfterValidator(_drop_zero_weights)]


class TeacherSpec(Strict):
    """The scripted teacher: weighted segment metrics, plus B-Pref's imperfect-teacher models."""

    criteria: Criteria = Field(default_factory=list, description="[teacher.criteria.NAME] tables: the "
                               "segment score is the sum of weight * metric, in order")
    beta: float | None = Field(None, gt=0, description="stochastic: Bradley-Terry rationality; None = hard")
    epsilon: float = Field(0.0, ge=0, le=1, description="mistake: probability of flipping a label")
    skip: float | None = Field(None, description="skip: mark pairs incomparable (3) when both scores are "
                               "below this; None = off")
    equal: float = Field(0.0, ge=0, description="equal: call a tie when |score difference| is below")
    gamma: float = Field(1.0, gt=0, le=1, description="myopic: weight gamma^(T-1-t) on step t")
    seed: int | None = Field(None, description="noise and tie-break seed; None = sim.seed")


class QuerySpec(Strict):
    """Which sampled pairs the labeller is asked about, and how many per round (active selection)."""

    rule: str = Field("uniform", description="query rule: 'uniform' (at random), 'disagreement' (the ensemble "
                      "members' preference probabilities spread most), 'entropy' (the ensemble mean closest to "
                      "0.5) or an installed plug-in's name")
    candidates: int = Field(1, ge=1, le=64, description="candidate pairs sampled per pair asked about; the rule "
                            "keeps the best of them (1 = no choice)")
    uniform_share: float = Field(0.0, ge=0, le=1, description="share of each iteration's pairs taken at random "
                                 "among the candidates before the rule picks the rest")
    decay: float = Field(1.0, gt=0, le=1, description="pairs_per_iteration is multiplied by this after every "
                         "relabel round")
    min_pairs_per_iteration: int = Field(1, ge=0, description="the floor of the decayed pairs per iteration")
    stop_after_stable: int = Field(0, ge=0, description="stop asking after this many relabel rounds in a row "
                                   "with a stable predictor (0 = never stop); asking resumes when the ensemble "
                                   "disagrees again on the policy's new segments")
    stable_accuracy: float = Field(0.02, ge=0, le=1, description="a round is stable when validation accuracy "
                                   "moved at most this much ...")
    stable_disagreement: float = Field(0.05, ge=0, le=0.5, description="... and the members' mean spread of "
                                       "the preference probability over the candidates was below this")

    @property
    def needs_committee(self) -> bool:
        """Whether choosing or stopping reads every ensemble member's prediction."""
        return self.rule != "uniform" or self.candidates > 1 or self.stop_after_stable > 0


class PreferenceSpec(Strict):
    enabled: bool = Field(True, description="false = PPO on the environment reward alone")
    beta: float = Field(1.0, ge=0, description="PPO reward = r_E + beta * r_p (predicted preference reward)")
    predictor: Literal["transformer", "mlp"] = Field("transformer", description="reward predictor model")
    seq_len: int = Field(1, ge=1, le=64, description="policy steps of history the predictor sees")
    layers: int = Field(6, ge=1, le=24, description="transformer layers")
    embed_dim: int = Field(128, ge=8, le=2048, description="transformer width")
    heads: int = Field(8, ge=1, le=64, description="attention heads (divide embed_dim)")
    attention: Literal["banded", "window"] = Field(
        "banded", description="transformer with seq_len > 1: 'banded' = one pass over a segment, rotary "
        "positions, each block looking back part of the window (fast); 'window' = the paper's network, each "
        "step's reward from its own zero-padded window, sinusoidal positions, full causal attention per block")
    mlp_hidden: list[int] = Field(default_factory=lambda: [256, 256], description="mlp predictor hidden sizes")
    ensemble_size: int = Field(9, ge=1, le=64, description="predictors trained (M)")
    keep: int = Field(3, ge=1, le=64, description="best predictors (by validation loss) kept for the reward")
    n_min: int = Field(30, ge=0, description="fewest epochs a member trains before the early stop may fire "
                       "(Algorithm 1's N_min)")
    n_max: int = Field(90, ge=1, description="most epochs a member trains (N_max)")
    alpha: float = Field(1.3, gt=0, description="early stop: a member stops once its validation loss exceeds "
                         "alpha times its training loss")
    epsilon: float = Field(0.15, ge=0, lt=1, description="label smoothing of the preference loss")
    val_fraction: float = Field(0.1, gt=0, lt=1, description="share of the pairs held out for validation")
    dataset_size: int = Field(500, ge=1, description="labelled pairs kept (FIFO)")
    initial_pairs: int = Field(500, ge=1, description="pairs labelled before the first fit")
    relabel_interval: int = Field(100, ge=1, description="PPO iterations between labelling rounds")
    pairs_per_iteration: int = Field(1, ge=1, description="segment pairs collected per PPO iteration")
    sampling: str = Field("latest", description="pair selector: 'latest' (this iteration's segments), "
                          "'full_process' (a reservoir of all seen) or an installed plug-in's name")
    lr: float = Field(9e-4, gt=0, description="predictor learning rate")
    weight_decay: float = Field(1e-4, ge=0, description="predictor weight decay")
    batch_size: int = Field(256, ge=1, description="predictor batch size, pairs")
    background: bool = Field(True, description="label and refit in a background thread while PPO goes on")
    queries: QuerySpec = Field(default_factory=QuerySpec, description="active pair selection and the query "
                               "schedule")
    reward_offset: Literal["fit", "zero_mean", "zero_min"] = Field(
        "fit", description="the constant of r_p, which preferences leave free (a segment pair's labels only "
        "see return differences): 'fit' = as the fit left it; 'zero_mean' = shifted to mean 0 over the "
        "labelled steps; 'zero_min' = shifted so the lowest labelled step gets 0 (r_p >= 0 on the data: "
        "staying alive never costs preference reward)")

    @model_validator(mode="after")
    def _consistent(self) -> PreferenceSpec:
        if self.keep > self.ensemble_size:
            raise ValueError(f"keep ({self.keep}) must not exceed ensemble_size ({self.ensemble_size})")
        if self.n_min > self.n_max:
            raise ValueError(f"n_min ({self.n_min}) must not exceed n_max ({self.n_max})")
        if self.embed_dim % self.heads:
            raise ValueError(f"embed_dim ({self.embed_dim}) must be divisible by heads ({self.heads})")
        return self


class PpoSpec(Strict):
    actor_hidden: list[int] = Field(default_factory=lambda: [512, 256, 128], description="actor hidden sizes")
    critic_hidden: list[int] = Field(default_factory=lambda: [512, 256, 128], description="critic hidden sizes")
    activation: Literal["elu", "relu", "tanh", "selu", "lrelu"] = Field("elu", description="hidden activation")
    init_noise_std: float = Field(1.0, gt=0, description="initial action noise std")
    learning_rate: float = Field(1e-3, gt=0, description="initial learning rate")
    schedule: Literal["adaptive", "fixed"] = Field("adaptive", description="learning rate from the KL, or fixed")
    desired_kl: float = Field(0.01, gt=0, description="target KL of the adaptive schedule")
    clip_param: float = Field(0.2, gt=0, description="PPO ratio clip")
    entropy_coef: float = Field(0.01, ge=0, description="entropy bonus coefficient")
    value_loss_coef: float = Field(1.0, ge=0, description="value loss coefficient")
    num_learning_epochs: int = Field(5, ge=1, description="epochs per PPO update")
    num_mini_batches: int = Field(4, ge=1, description="mini-batches per epoch")
    gamma: float = Field(0.99, gt=0, le=1, description="discount")
    lam: float = Field(0.95, ge=0, le=1, description="GAE lambda")
    max_grad_norm: float = Field(1.0, gt=0, description="gradient norm clip")
    num_steps_per_env: int = Field(24, ge=1, description="rollout steps per env per iteration")
    empirical_normalization: bool = Field(False, description="normalise observations by running statistics")
    reward_scale: float = Field(1.0, gt=0, description="PPO sees reward_scale * (r_E + beta * r_p); the "
                                "optimum is unchanged, the critic's targets are smaller")
    only_positive_env_reward: bool = Field(False, description="clip r_E at 0 before r_p is added "
                                           "(legged_gym's only_positive_rewards: a negative step is not "
                                           "worth ending the episode early for)")
    scale_by_dt: bool = Field(True, description="true: PPO's reward is also multiplied by the policy step "
                              "(legged_gym's convention, which the paper's Isaac Gym envs follow: the appendix "
                              "weights are per second); false: the weights are per policy step")


class TrainSpec(Strict):
    iterations: int = Field(2000, ge=1, description="PPO iterations")
    save_interval: int = Field(50, ge=1, description="iterations between checkpoints")
    run_dir: str = Field("runs", description="root folder of runs")
    device: Literal["cpu", "cuda"] = Field("cpu", description="torch device of PPO and the predictor")
    torch_threads: int = Field(2, ge=1, description="threads torch uses for the PPO update and predictor fits "
                               "(rollouts run torch on one thread beside MuJoCo's); measure on your machine "
                               "(docs/benchmarks.md)")
    init_from: str | None = Field(None, description="start the policy from another run's checkpoint: "
                                  "'RUN' (its newest) or 'RUN:CHECKPOINT' (iterations done); a fresh "
                                  "predictor, dataset, optimizer and iteration 0 (lapp train --init-from)")
    init_critic: bool = Field(False, description="with init_from: also copy the critic (false: a fresh "
                              "critic, since the source's values are for its own reward)")
    logger: Literal["tensorboard", "wandb"] = Field(
        "tensorboard", description="where the run's scalars go: TensorBoard files in events/, or those and a "
        "Weights & Biases run through rsl_rl's W&B writer (pip install 'lapp-cli[wandb]'; WANDB_MODE, "
        "WANDB_ENTITY, WANDB_API_KEY as wandb reads them)")
    wandb_project: str = Field("lapp", min_length=1, description="with logger = 'wandb': the W&B project")


class SuccessCondition(Strict):
    metric: str | None = Field(None, description="episode metric (registry name); default = the table key")
    min: float | None = Field(None, description="holds when metric >= min")
    max: float | None = Field(None, description="holds when metric <= max")
    last_s: float | None = Field(None, gt=0, description="over the episode's last seconds only; None = whole")
    params: dict[str, Any] = Field(default_factory=dict, description="the metric's parameters")
    enabled: bool = Field(True, description="false drops the condition (e.g. one an extended file gives)")

    @model_validator(mode="after")
    def _bounded(self) -> SuccessCondition:
        if self.min is None and self.max is None:
            raise ValueError("give min, max or both")
        return self


class SuccessSpec(Strict):
    description: str = Field("", description="what success means, printed by `lapp eval`")
    no_termination: bool = Field(True, description="an episode that ends in a termination has failed")
    conditions: dict[str, SuccessCondition] = Field(
        default_factory=dict, description="[eval.success.conditions.NAME] tables: every one must hold")


class EvalSpec(Strict):
    success: SuccessSpec | None = Field(None, description="when an episode succeeded (lapp eval --metric "
                                        "success_rate); None = not defined for the task")


class TaskSpec(Strict):
    task: TaskInfo = Field(description="name, description and extends")
    sim: SimSpec = Field(default_factory=SimSpec, description="simulation")
    observation: ObservationSpec = Field(default_factory=ObservationSpec, description="policy/critic inputs")
    reward: dict[str, RewardTermSpec] = Field(default_factory=dict, description="environment reward terms: "
                                              "NAME = { weight = w, params... }")
    state: StateSpec = Field(default_factory=StateSpec, description="state the LLM and the predictor see")
    prompt: PromptSpec = Field(default_factory=PromptSpec, description="the LLM prompt")
    llm: LlmSpec = Field(default_factory=LlmSpec, description="the labeller")
    teacher: TeacherSpec = Field(default_factory=TeacherSpec, description="the scripted teacher")
    preference: PreferenceSpec = Field(default_factory=PreferenceSpec, description="preference learning")
    ppo: PpoSpec = Field(default_factory=PpoSpec, description="PPO")
    train: TrainSpec = Field(default_factory=TrainSpec, description="the run")
    eval: EvalSpec = Field(default_factory=EvalSpec, description="lapp eval")
    # Set by the loader, never read from a file: files named in the task (templates, replay files) are found
    # next to it.  Excluded from every dump, so a saved spec.toml does not carry the path it was loaded from.
    source_file: Path | None = Field(default=None, exclude=True, description="the task file it was loaded from")

    @field_validator("source_file", mode="before")
    @classmethod
    def _not_from_a_file(cls, value: Any) -> Any:
        """A file that says ``source_file = ...`` gets the unknown-key error of any other stray key."""
        raise PydanticCustomError("extra_forbidden", "Extra inputs are not permitted")

    def __eq__(self, other: object) -> bool:
        """Same tables, wherever each was loaded from."""
        if not isinstance(other, TaskSpec):
            return NotImplemented
        return self.model_dump() == other.model_dump()

    __hash__ = None  # type: ignore[assignment]


# --- the schema, for `lapp tasks schema` ------------------------------------------------------------------

def _type_name(annotation: Any) -> str:
    """``float | None``, ``list[int]``, ``'a' | 'b'``: short and readable."""
    import types
    import typing

    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is Annotated:
        return _type_name(args[0])
    if origin is Literal:
        return " | ".join(repr(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return " | ".join("None" if a is type(None) else _type_name(a) for a in args)
    if origin is not None:
        name = getattr(origin, "__name__", str(origin))
        return f"{name}[{', '.join(_type_name(a) for a in args)}]"
    return getattr(annotation, "__name__", str(annotation))


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    import typing

    found = [annotation] if isinstance(annotation, type) and issubclass(annotation, BaseModel) else []
    for arg in typing.get_args(annotation):
        found += _models_in(arg)
    return found


def _default_text(info: Any) -> str:
    if info.is_required():
        return "required"
    value = info.get_default(call_default_factory=True)
    if isinstance(value, list) and value and isinstance(value[0], BaseModel):
        return f"{len(value)} entries"
    text = "None" if value is None else repr(value.model_dump() if isinstance(value, BaseModel) else value)
    return text if len(text) <= 40 else text[:37] + "..."


def schema_rows(model: type[BaseModel] | None = None, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """``(dotted key, type, default, description)`` of every key a task file can hold, nested tables
    flattened; NAME stands for the key of a named table (a criterion, a state variable, a reward term)."""
    model = model or TaskSpec
    rows: list[tuple[str, str, str, str]] = []
    for name, info in model.model_fields.items():
        if info.exclude:  # set by the loader, not a key of the file
            continue
        key = f"{prefix}{name}"
        inner = _models_in(info.annotation)
        if key in NAMED_TABLES:  # tables of entries: the entry's fields, then order and enabled
            rows.append((key, "tables", _default_text(info), info.description or ""))
            if inner:
                rows += [r for r in schema_rows(inner[0], f"{key}.NAME.") if not r[0].endswith(".NAME.name")]
            rows += [(f"{key}.NAME.{k}", "int" if k == "order" else "bool", "required" if k == "order" else
                      "True", text) for k, text in TABLE_KEYS.items()]
        elif inner and _type_name(info.annotation).startswith("dict["):  # NAME = { ... }
            rows.append((key, "tables", _default_text(info), info.description or ""))
            rows += schema_rows(inner[0], f"{key}.NAME.")
        elif inner:  # a nested table
            rows.append((key, "table", "", info.description or ""))
            rows += schema_rows(inner[0], f"{key}.")
        else:
            rows.append((key, _type_name(info.annotation), _default_text(info), info.description or ""))
    return rows
