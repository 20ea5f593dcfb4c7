"""Pydantic models of a task TOML.  Defaults are the paper's (see docs/method.md in the shared notes).

Every model forbids unknown keys, so a misspelt key is an error that names the key (and a close match).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Range = tuple[float, float]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


def _ordered(value: Range) -> Range:
    if value[0] > value[1]:
        raise ValueError(f"range low {value[0]} is above high {value[1]}")
    return value


class TaskInfo(Strict):
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    extends: str | None = None  # resolved by the loader; kept for the record
    replace: list[str] = Field(
        default_factory=list,
        description="dotted keys this file replaces instead of merging into the extended file (e.g. 'reward')")


class SolverSpec(Strict):
    cone: Literal["pyramidal", "elliptic"] = "pyramidal"
    impratio: float = Field(10.0, ge=1.0, description="friction-to-normal impedance ratio; 10 keeps a "
                            "loaded foot from creeping (1 lets it slide ~3 cm/s at 0.9 mu N) at no extra cost")
    iterations: int = Field(4, ge=1, le=1000)
    ls_iterations: int = Field(8, ge=1, le=1000)
    nthread: int = Field(0, ge=0, description="0 = one thread per available core")


class ControlSpec(Strict):
    action_scale: float = Field(0.25, gt=0)
    kp: float = Field(20.0, ge=0)
    kd: float = Field(0.5, ge=0)
    clip_actions: float = Field(100.0, gt=0)
    soft_joint_limit: float = Field(0.9, gt=0, le=1, description="share of each joint range, about its "
                                    "middle, inside which joint_limit_violation is 0")


class TerrainSpec(Strict):
    type: Literal["plane", "stairs", "obstacles", "slope", "wave"] = "plane"
    tile_size: float = Field(8.0, gt=0, description="side of one square terrain tile, m")
    rows: int = Field(4, ge=1, le=64)
    cols: int = Field(4, ge=1, le=64)
    difficulty: float = Field(0.5, ge=0, le=1, description="0 = easiest, 1 = hardest; scales the parameters")
    step_height: float = Field(0.1, ge=0, le=0.5, description="stairs: riser height at difficulty 1, m")
    step_width: float = Field(0.31, gt=0, le=2.0, description="stairs: tread depth, m")
    slope: float = Field(0.3, ge=0, le=1.0, description="slope: rise over run at difficulty 1")
    obstacle_height: float = Field(0.1, ge=0, le=0.5, description="obstacles: max block height at difficulty 1, m")
    obstacle_size: Range = Field((0.4, 1.2), description="obstacles: block side range, m")
    num_obstacles: int = Field(20, ge=0, le=500, description="obstacles per tile")
    amplitude: float = Field(0.1, ge=0, le=1.0, description="wave: height amplitude at difficulty 1, m")
    wavelength: float = Field(2.0, gt=0, description="wave: wavelength, m")
    friction: float = Field(1.0, ge=0)
    restitution: float = Field(0.0, ge=0, le=1)

    _check_size = field_validator("obstacle_size")(_ordered)


class RandomizationSpec(Strict):
    friction: Range | None = Field(None, description="range of ground/foot friction; None = off")
    restitution: Range | None = None
    added_mass: Range | None = Field(None, description="kg added to the base")
    mass_scale: Range | None = Field(None, description="scale of every body's mass")
    push_interval_s: float | None = Field(None, gt=0)
    push_vel: float = Field(1.0, ge=0, description="max horizontal velocity kick, m/s")
    air_start_fraction: float = Field(0.0, ge=0, le=1, description="share of episodes that start in the air")
    air_start_height: Range = (0.5, 1.0)
    air_start_pitch: Range = (-0.5, 0.5)

    _check = field_validator("friction", "restitution", "added_mass", "mass_scale", "air_start_height",
                             "air_start_pitch")(lambda v: v if v is None else _ordered(v))


class CommandSpec(Strict):
    lin_vel_x: Range = (0.0, 2.2)
    lin_vel_y: Range = (0.0, 0.0)
    ang_vel_yaw: Range = (0.0, 0.0)
    resample_s: float = Field(10.0, gt=0)
    enabled: bool = True

    _check = field_validator("lin_vel_x", "lin_vel_y", "ang_vel_yaw")(_ordered)


class TerminationSpec(Strict):
    base_contact: bool = True
    max_roll: float | None = Field(None, gt=0, description="rad; None = no limit")
    max_pitch: float | None = Field(None, gt=0, description="rad; None = no limit")
    min_base_height: float | None = Field(None, description="m above terrain; None = no limit")


class InitSpec(Strict):
    base_height: float = Field(0.42, gt=0)
    joint_pos_scale: Range = Field((0.5, 1.5), description="reset joints to default x U(range), clipped "
                                   "to the joint limits")
    base_vel: float = Field(0.5, ge=0, description="reset base linear and angular velocity U(-v, v) each")
    default_joint_pos: dict[str, float] = Field(
        default_factory=lambda: {"hip_left": 0.1, "hip_right": -0.1, "thigh_front": 0.8,
                                 "thigh_rear": 1.0, "calf": -1.5})

    _check_scale = field_validator("joint_pos_scale")(_ordered)

    @field_validator("default_joint_pos")
    @classmethod
    def _known_joints(cls, v: dict[str, float]) -> dict[str, float]:
        allowed = {"hip_left", "hip_right", "thigh_front", "thigh_rear", "calf"}
        unknown = set(v) - allowed
        if unknown:
            raise ValueError(f"unknown joint group(s) {sorted(unknown)}; expected {sorted(allowed)}")
        missing = allowed - set(v)
        if missing:
            raise ValueError(f"missing joint group(s) {sorted(missing)}")
        return v


class SimSpec(Strict):
    backend: str = "mujoco"
    robot: str = "go2"
    num_envs: int = Field(512, ge=1, le=65536)
    dt: float = Field(0.005, gt=0, le=0.05, description="physics time step, s")
    decimation: int = Field(4, ge=1, le=100, description="physics steps per policy step")
    episode_length_s: float = Field(20.0, gt=0)
    seed: int = 0
    solver: SolverSpec = Field(default_factory=SolverSpec)
    control: ControlSpec = Field(default_factory=ControlSpec)
    terrain: TerrainSpec = Field(default_factory=TerrainSpec)
    randomization: RandomizationSpec = Field(default_factory=RandomizationSpec)
    commands: CommandSpec = Field(default_factory=CommandSpec)
    termination: TerminationSpec = Field(default_factory=TerminationSpec)
    init: InitSpec = Field(default_factory=InitSpec)

    @property
    def policy_dt(self) -> float:
        return self.dt * self.decimation


class ObsTerm(Strict):
    name: str
    scale: float = 1.0
    noise: float = Field(0.0, ge=0, description="half-width of uniform noise added before scaling")


def _default_obs() -> list[ObsTerm]:
    return [ObsTerm(name="base_lin_vel", scale=2.0), ObsTerm(name="base_ang_vel", scale=0.25),
            ObsTerm(name="projected_gravity"), ObsTerm(name="command", scale=2.0),
            ObsTerm(name="joint_pos_rel"), ObsTerm(name="joint_vel", scale=0.05),
            ObsTerm(name="actions")]


class ObservationSpec(Strict):
    policy: list[ObsTerm] = Field(default_factory=_default_obs)
    critic: list[ObsTerm] | None = Field(None, description="None = same as the policy (no privileged obs)")


class RewardTermSpec(BaseModel):
    """``name = {weight = w, param = value, ...}``; the parameters are checked against the term registry."""

    model_config = ConfigDict(extra="allow")
    weight: float

    @property
    def params(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


class LlmVar(Strict):
    name: str
    decimals: int = Field(2, ge=0, le=6)
    label: str | None = Field(None, description="name shown to the LLM; default = the state name")


def _default_llm_vars() -> list[LlmVar]:
    return [LlmVar(name="command", decimals=1), LlmVar(name="base_lin_vel", decimals=2),
            LlmVar(name="base_ang_vel", decimals=2), LlmVar(name="base_height", decimals=2),
            LlmVar(name="base_rpy", decimals=2), LlmVar(name="feet_contacts", decimals=0)]


class StateSpec(Strict):
    llm: list[LlmVar] = Field(default_factory=_default_llm_vars)
    predictor: list[str] = Field(default_factory=lambda: ["command", "base_lin_vel", "base_ang_vel",
                                                          "base_height", "base_rpy", "feet_contacts"])
    predictor_components: dict[str, list[int]] = Field(
        default_factory=lambda: {"command": [0]},
        description="optional subset of components per predictor variable (e.g. command x only)")
    predictor_include_obs: bool = False
    predictor_include_action: bool = False


class PromptSpec(Strict):
    template: str = "prompts/plane.md"
    segment_length: int = Field(24, ge=2, le=1000)
    pairs_per_prompt: int = Field(5, ge=1, le=50)
    serialization: Literal["compact", "verbose"] = "compact"
    pool_size: int = Field(20000, ge=2, description="full_process: segments kept in the reservoir of all seen")


class LlmSpec(Strict):
    labeller: str = Field("scripted", description="'scripted', 'replay:<labels file>', or a litellm model")
    api_base: str | None = None
    api_key_env: str | None = Field(None, description="NAME of the environment variable holding the key")
    extra: dict[str, Any] = Field(default_factory=dict, description="extra provider parameters")
    samples: int = Field(15, ge=1, le=128)
    use_n: bool | None = Field(None, description="ask for n samples in one call; None = by provider")
    temperature: float = Field(1.0, ge=0, le=2)
    max_tokens: int = Field(64, ge=1)
    concurrency: int = Field(8, ge=1, le=256)
    timeout_s: float = Field(60.0, gt=0)
    retries: int = Field(5, ge=0, le=50)
    backoff_initial_s: float = Field(1.0, gt=0, description="first retry wait (exponential, with jitter)")
    backoff_max_s: float = Field(60.0, gt=0, description="longest wait between retries, Retry-After included")
    max_cost_usd: float = Field(5.0, ge=0)
    on_budget: Literal["continue", "stop"] = "continue"
    on_failure: Literal["continue", "stop"] = Field(
        "continue", description="after max_failed_rounds labelling rounds in a row without one usable label: "
        "'continue' trains on with the current predictor (and warns), 'stop' checkpoints and exits")
    max_failed_rounds: int = Field(3, ge=1, description="consecutive failed labelling rounds before the run "
                                   "warns (on_failure = 'continue') or stops (on_failure = 'stop')")
    price_input_per_mtok: float | None = Field(None, ge=0)
    price_output_per_mtok: float | None = Field(None, ge=0)
    cache: str = "~/.cache/lapp/llm"
    scripted_agreement: bool = True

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
    metric: str
    weight: float
    params: dict[str, Any] = Field(default_factory=dict)
    gate: str | None = Field(None, description="metric that must be >= gate_min for this term to count")
    gate_min: float = 0.5
    gate_params: dict[str, Any] = Field(default_factory=dict)
    gate_fallback: float = Field(0.0, description="metric value used while the gate is closed: 0 = the term "
                                 "does not count; a penalty's worst value makes failing the gate never pay")


class TeacherSpec(Strict):
    """The scripted teacher: weighted segment metrics, plus B-Pref's imperfect-teacher models."""

    criteria: list[CriterionSpec] = Field(default_factory=list)
    beta: float | None = Field(None, gt=0, description="stochastic: Bradley-Terry rationality; None = hard")
    epsilon: float = Field(0.0, ge=0, le=1, description="mistake: probability of flipping a label")
    skip: float | None = Field(None, description="skip: mark pairs incomparable (3) when both scores are "
                               "below this; None = off")
    equal: float = Field(0.0, ge=0, description="equal: call a tie when |score difference| is below")
    gamma: float = Field(1.0, gt=0, le=1, description="myopic: weight gamma^(T-1-t) on step t")
    seed: int | None = Field(None, description="noise and tie-break seed; None = sim.seed")


class PreferenceSpec(Strict):
    enabled: bool = True
    beta: float = Field(1.0, ge=0)
    predictor: Literal["transformer", "mlp"] = "transformer"
    seq_len: int = Field(1, ge=1, le=64)
    layers: int = Field(6, ge=1, le=24)
    embed_dim: int = Field(128, ge=8, le=2048)
    heads: int = Field(8, ge=1, le=64)
    mlp_hidden: list[int] = Field(default_factory=lambda: [256, 256])
    ensemble_size: int = Field(9, ge=1, le=64)
    keep: int = Field(3, ge=1, le=64)
    n_min: int = Field(30, ge=0)
    n_max: int = Field(90, ge=1)
    alpha: float = Field(1.3, gt=0)
    epsilon: float = Field(0.15, ge=0, lt=1)
    val_fraction: float = Field(0.1, gt=0, lt=1)
    dataset_size: int = Field(500, ge=1)
    initial_pairs: int = Field(500, ge=1)
    relabel_interval: int = Field(100, ge=1)
    pairs_per_iteration: int = Field(1, ge=1)
    sampling: Literal["latest", "full_process"] = "latest"
    lr: float = Field(9e-4, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    batch_size: int = Field(256, ge=1)
    background: bool = Field(True, description="label and refit in a background thread while PPO goes on")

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
    actor_hidden: list[int] = Field(default_factory=lambda: [512, 256, 128])
    critic_hidden: list[int] = Field(default_factory=lambda: [512, 256, 128])
    activation: Literal["elu", "relu", "tanh", "selu", "lrelu"] = "elu"
    init_noise_std: float = Field(1.0, gt=0)
    learning_rate: float = Field(1e-3, gt=0)
    schedule: Literal["adaptive", "fixed"] = "adaptive"
    desired_kl: float = Field(0.01, gt=0)
    clip_param: float = Field(0.2, gt=0)
    entropy_coef: float = Field(0.01, ge=0)
    value_loss_coef: float = Field(1.0, ge=0)
    num_learning_epochs: int = Field(5, ge=1)
    num_mini_batches: int = Field(4, ge=1)
    gamma: float = Field(0.99, gt=0, le=1)
    lam: float = Field(0.95, ge=0, le=1)
    max_grad_norm: float = Field(1.0, gt=0)
    num_steps_per_env: int = Field(24, ge=1)
    empirical_normalization: bool = False
    reward_scale: float = Field(1.0, gt=0, description="PPO sees reward_scale * (r_E + beta * r_p); the "
                                "optimum is unchanged, the critic's targets are smaller")


class TrainSpec(Strict):
    iterations: int = Field(2000, ge=1)
    save_interval: int = Field(50, ge=1)
    run_dir: str = "runs"
    device: Literal["cpu", "cuda"] = "cpu"
    torch_threads: int = Field(1, ge=1, description="1 is fastest beside MuJoCo's threads on a CPU")


class TaskSpec(Strict):
    task: TaskInfo
    sim: SimSpec = Field(default_factory=SimSpec)
    observation: ObservationSpec = Field(default_factory=ObservationSpec)
    reward: dict[str, RewardTermSpec] = Field(default_factory=dict)
    state: StateSpec = Field(default_factory=StateSpec)
    prompt: PromptSpec = Field(default_factory=PromptSpec)
    llm: LlmSpec = Field(default_factory=LlmSpec)
    teacher: TeacherSpec = Field(default_factory=TeacherSpec)
    preference: PreferenceSpec = Field(default_factory=PreferenceSpec)
    ppo: PpoSpec = Field(default_factory=PpoSpec)
    train: TrainSpec = Field(default_factory=TrainSpec)
