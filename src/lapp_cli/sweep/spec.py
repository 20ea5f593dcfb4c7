"""A sweep file: tasks x named settings x seeds, what every trial trains with, and how each is evaluated.

    [sweep]
    tasks = ["plane"]
    seeds = [0, 1, 2]
    iterations = 300
    set = ["train.save_interval=25"]     # every trial
    threads = 1                          # per trial: MuJoCo's and torch's threads
    parallel = 2                         # trials at once on this machine

    [settings]                           # name = the --set overrides of that setting
    lapp = []
    ppo = ["preference.enabled=false"]
    # or a table: the setting on some of the tasks only (a baseline that reads no prompt runs once)
    # ppo = { set = ["preference.enabled=false"], tasks = ["cadence_high"] }

    [eval]
    metrics = ["velocity_tracking", "gait", "fall_rate"]
    command = 1.0
    checkpoints = "all"                  # "all", "latest" or a list of iterations

    [eval.criterion]                     # minutes and env steps to the first checkpoint meeting all of these
    velocity_error = { max = 0.1 }
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator

from lapp_cli.spec.errors import SpecError
from lapp_cli.spec.loader import apply_overrides, read_toml
from lapp_cli.spec.models import Bound, Strict


class SweepEval(Strict):
    metrics: list[str] = Field(default_factory=list, description="lapp eval metrics (empty: no evaluation)")
    command: float | None = Field(None, description="the eval command, m/s (None: the task's default)")
    episodes: int = Field(8, ge=1, description="episodes per evaluated checkpoint")
    checkpoints: Literal["all", "latest"] | list[int] = Field("all", description="which checkpoints to evaluate")
    criterion: dict[str, Bound] = Field(default_factory=dict, description="metric = {min, max}: `lapp report` "
                                        "gives minutes and env steps to the first checkpoint meeting all")


class SweepInfo(Strict):
    name: str | None = Field(None, description="the sweep folder's name (default: the file's stem)")
    tasks: list[str] = Field(min_length=1, description="task names or files")
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2], min_length=1, description="seeds of every cell")
    iterations: int | None = Field(None, ge=1, description="PPO iterations of every trial (None: the task's)")
    set: list[str] = Field(default_factory=list, description="--set overrides of every trial")
    init_from: str | None = Field(None, description="every trial starts from this run (lapp train --init-from)")
    needs_init_from: bool = Field(False, description="the sweep is about warm starts: refuse to run until "
                                  "init_from is given (e.g. --set 'sweep.init_from=\"runs/plane/RUN\"')")
    threads: int = Field(1, ge=1, description="MuJoCo and torch threads of one trial (and its Ray CPUs)")
    parallel: int | None = Field(None, ge=1, description="trials at once locally (default: cores // threads)")
    max_cost_usd: float | None = Field(None, ge=0, description="LLM budget of the whole sweep, USD (the sum "
                                       "over trials never exceeds it); None: each trial's own llm.max_cost_usd")

    @field_validator("name")
    @classmethod
    def _plain_name(cls, value: str | None) -> str | None:
        if value is not None and (not value or "/" in value or value.startswith(".")):
            raise ValueError("a folder name: no '/', not empty, not starting with '.'")
        return value


class Setting(Strict):
    set: list[str] = Field(default_factory=list, description="the setting's --set overrides")
    tasks: list[str] | None = Field(None, min_length=1, description="the sweep's tasks it runs on (None: all)")


class SweepSpec(Strict):
    sweep: SweepInfo = Field(description="tasks, seeds, iterations and per-trial resources")
    settings: dict[str, Setting] = Field(default_factory=lambda: {"default": Setting()},
                                         description="setting name = its --set overrides, or "
                                         "{set = [...], tasks = [...]} to run it on some tasks only")
    eval: SweepEval = Field(default_factory=SweepEval, description="evaluation of every finished trial")

    @field_validator("settings", mode="before")
    @classmethod
    def _names(cls, value: Any) -> Any:
        if not isinstance(value, dict):
            raise ValueError("a table: setting name = its --set overrides")
        if not value:
            raise ValueError("give at least one setting (a name = [] runs the task file as it is)")
        for name in value:
            if not name.replace("_", "").replace("-", "").isalnum():
                raise ValueError(f"setting name {name!r}: letters, digits, '-' and '_' only")
        return {name: {"set": v} if isinstance(v, list) else v for name, v in value.items()}

    def cells(self) -> list[tuple[str, str, list[str]]]:
        """(task, setting name, the setting's overrides) of every cell, tasks first; a setting that names its
        tasks only on those."""
        return [(task, name, setting.set) for task in self.sweep.tasks for name, setting in self.settings.items()
                if setting.tasks is None or task in setting.tasks]

    @property
    def parallel(self) -> int:
        return self.sweep.parallel or max(1, (os.cpu_count() or 1) // self.sweep.threads)


def load_sweep(path: str | Path, overrides: list[str] | None = None) -> SweepSpec:
    """The sweep file with ``--set KEY=VALUE`` overrides of its own keys (e.g. ``sweep.init_from="runs/..."``),
    validated; SpecError naming the file and each bad key otherwise."""
    path = Path(path)
    if not path.is_file():
        raise SpecError(path, None, "sweep file not found")
    data, _ = apply_overrides(read_toml(path), overrides or [])
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            key = ".".join(str(p) for p in err["loc"])
            message = ("unknown key" if err["type"] == "extra_forbidden" else
                       "required key is missing" if err["type"] == "missing" else
                       err["msg"].removeprefix("Value error, "))
            problems.append(SpecError(path, key, message))
        raise SpecError.many(problems) from None
    problems = [SpecError(path, f"settings.{name}.tasks", f"{task!r} is not one of sweep.tasks "
                          f"({', '.join(spec.sweep.tasks)})")
                for name, setting in spec.settings.items() for task in setting.tasks or []
                if task not in spec.sweep.tasks]
    if problems:
        raise SpecError.many(problems)
    if spec.sweep.name is None:
        spec.sweep.name = path.stem
    return spec


def dumps_sweep(spec: SweepSpec) -> str:
    """The sweep as it runs (file and overrides), as TOML: what a sweep folder keeps."""
    import tomli_w

    return tomli_w.dumps(spec.model_dump(mode="json", exclude_none=True))
