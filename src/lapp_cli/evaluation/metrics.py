"""What ``lapp eval --metric NAME`` reports, as data over the registry's metrics, and how it is summarised.

Each eval metric is a group of rows; a row is one registry metric (``lapp_cli.metrics``) evaluated over
each whole episode, then summarised over the K episodes (mean, std, min, max).  Nothing is computed here
that the registry does not define, except the per-episode flags ``fall_rate`` and ``success_rate``.

Success is defined per task, in the task file's ``[eval.success]``, as conditions on the same
registry metrics.

A metric that has nothing to measure (an episode of zero steps, or all-NaN state) is NaN, with an
``EmptyEpisodeWarning``; the summary is then over the episodes that gave a number (``n`` counts them).
"""

from __future__ import annotations

import difflib
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from lapp_cli.metrics import METRICS
from lapp_cli.metrics.library import episode_metric
from lapp_cli.spec.errors import SpecError
from lapp_cli.state import FEET, schema_for

if TYPE_CHECKING:
    from lapp_cli.spec.models import TaskSpec


class EmptyEpisodeWarning(RuntimeWarning):
    """An eval metric had no data in an episode; its value there is NaN."""


def metric_value(metric: str, episode: dict[str, np.ndarray], dt: float, params: dict[str, Any] | None = None
                 ) -> float:
    """``episode_metric``, but NaN with a warning (never an exception) when the episode gives no number."""
    steps = min((len(v) for v in episode.values()), default=0)
    if steps == 0:
        warnings.warn(f"{metric}: an episode has no steps; its value is NaN", EmptyEpisodeWarning, stacklevel=2)
        return float("nan")
    try:
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # numpy's "mean of empty slice" and kin
            value = episode_metric(metric, episode, dt, params)
    except (ValueError, ZeroDivisionError, FloatingPointError) as exc:
        warnings.warn(f"{metric}: cannot compute over an episode ({exc}); its value is NaN", EmptyEpisodeWarning,
                      stacklevel=2)
        return float("nan")
    if not np.isfinite(value):
        warnings.warn(f"{metric}: no finite value over an episode (NaN state?); its value is NaN",
                      EmptyEpisodeWarning, stacklevel=2)
        return float("nan")
    return value


@dataclass(frozen=True)
class Row:
    label: str  # key in the table and the JSON
    metric: str  # registry metric
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def unit(self) -> str:
        """The registry metric's (one home for units: next to the metric's definition)."""
        return METRICS.get(self.metric).unit if self.metric in METRICS else ""


GROUPS: dict[str, tuple[Row, ...]] = {
    "sync_error": (Row("sync_error", "sync_error"),),
    "cadence": (Row("cadence", "cadence"),),
    "backflip_rotation": (Row("backflip_rotation", "backflip_rotation"),),
    "velocity_tracking": (Row("velocity_error", "velocity_error"), Row("forward_velocity", "forward_velocity")),
    "gait": (
        *(Row(f"contact_fraction_{f}", "contact_fraction", {"foot": f}) for f in FEET),
        *(Row(f"touchdown_rate_{f}", "touchdown_rate", {"foot": f}) for f in FEET),
        *(Row(f"foot_slip_{f}", "foot_slip", {"foot": f}) for f in FEET),
        Row("foot_slip", "foot_slip", {"foot": "mean"}),
    ),
}
FLAGS = ("success_rate", "fall_rate")  # per-episode flags rather than registry metrics
NAMES = (*GROUPS, *FLAGS)
# the units of what the flags write (fall_rate also writes the episodes' length)
FLAG_UNITS = {"success_rate": "fraction of episodes", "fall_rate": "fraction of episodes", "episode_length": "s"}


def unit_of(label: str) -> str:
    """The unit of an evaluated row (a key of ``lapp eval``'s metrics): "" when none is declared."""
    if label in FLAG_UNITS:
        return FLAG_UNITS[label]
    row = next((r for group in GROUPS.values() for r in group if r.label == label), None)
    return row.unit if row is not None else Row(label, label).unit


@dataclass(frozen=True)
class Condition:
    metric: str  # registry metric over the episode
    op: Literal[">=", "<="]
    value: float
    last_s: float | None = None  # over the episode's last seconds only; None = the whole episode
    params: dict[str, Any] = field(default_factory=dict)

    def holds(self, episode: dict[str, np.ndarray], dt: float) -> bool:
        if self.last_s is not None:
            n = max(1, round(self.last_s / dt))
            episode = {k: v[-n:] for k, v in episode.items()}
        x = metric_value(self.metric, episode, dt, self.params)
        return x >= self.value if self.op == ">=" else x <= self.value


@dataclass(frozen=True)
class SuccessRule:
    description: str
    conditions: tuple[Condition, ...]
    no_termination: bool = True  # an episode that ends in a termination has failed

    def succeeded(self, episode: dict[str, np.ndarray], dt: float, terminated: bool) -> bool:
        if terminated and self.no_termination:
            return False
        return all(c.holds(episode, dt) for c in self.conditions)


# Recorded for plots beside whatever the metrics need.
PLOT_STATE = ("feet_contacts", "base_height", "base_rpy", "projected_gravity", "base_pos")


def success_rule(spec: TaskSpec) -> SuccessRule | None:
    """The task's ``[eval.success]`` as a rule (its enabled conditions, min before max), or None when the task
    file (or one it extends) defines none."""
    success = spec.eval.success
    if success is None:
        return None
    conditions: list[Condition] = []
    for name, cond in success.conditions.items():
        if not cond.enabled:
            continue
        for op, bound in ((">=", cond.min), ("<=", cond.max)):
            if bound is not None:
                conditions.append(Condition(cond.metric or name, op, bound, cond.last_s, dict(cond.params)))
    if not conditions:
        return None
    return SuccessRule(success.description, tuple(conditions), success.no_termination)


def rows(name: str) -> tuple[Row, ...]:
    """The table rows of eval metric ``name``: a named group, or one row of a registry metric (plug-ins too)."""
    return GROUPS.get(name) or (Row(name, name),)


def cannot_compute(name: str, spec: TaskSpec) -> str | None:
    """Why the task cannot compute eval metric ``name``, or None when it can."""
    if name == "success_rate" and success_rule(spec) is None:
        return (f"success_rate is not defined for task {spec.task.name!r}: its task file has no "
                "[eval.success] with a condition (tasks/backflip.toml has one)")
    if name == "velocity_tracking" and not spec.sim.commands.enabled:
        return f"task {spec.task.name!r} has no velocity command (sim.commands.enabled = false)"
    if name in FLAGS:
        return None
    schema = schema_for(spec.sim.robot)
    missing = [v for row in rows(name) for v in METRICS.get(row.metric).requires if v not in schema]
    if missing:
        return (f"{name} reads {', '.join(dict.fromkeys(missing))}, which the {schema.name} family of robot "
                f"{spec.sim.robot!r} does not have")
    return None


def resolve(names: str | Sequence[str], spec: TaskSpec) -> list[str]:
    """Eval metric names from ``a,b`` or a list; ``all`` = every one the task can compute.  SpecError else."""
    items = [n.strip() for part in ([names] if isinstance(names, str) else names) for n in part.split(",")]
    items = [n for n in items if n]
    if not items:
        raise SpecError(None, "--metric", f"give at least one metric: {', '.join(NAMES)} or all")
    out: list[str] = []
    for name in items:
        if name == "all":
            out += [n for n in NAMES if cannot_compute(n, spec) is None and n not in out]
            continue
        if name not in NAMES and name not in METRICS:  # any registry metric, plug-ins included, is a row
            close = difflib.get_close_matches(name, [*NAMES, "all"], n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise SpecError(None, "--metric", f"unknown metric {name!r}{hint}; choose from "
                            f"{', '.join(NAMES)} or all")
        reason = cannot_compute(name, spec)
        if reason is not None:
            raise SpecError(None, "--metric", reason)
        if name not in out:
            out.append(name)
    return out


def required_state(names: Sequence[str], spec: TaskSpec) -> list[str]:
    """State variables to record so that ``names`` (and the plots) can be computed."""
    schema = schema_for(spec.sim.robot)
    wanted: list[str] = [v for v in PLOT_STATE if v in schema] or ["actions"]  # every family has actions
    metrics = [row.metric for n in names if n not in FLAGS for row in rows(n)]
    rule = success_rule(spec)
    if "success_rate" in names and rule is not None:
        metrics += [c.metric for c in rule.conditions]
    for metric in metrics:
        wanted += [v for v in METRICS.get(metric).requires if v not in wanted]
    return wanted


@dataclass
class Episodes:
    """K recorded episodes: each a dict of (T_k, *shape) state arrays, and whether it ended in a termination."""

    data: list[dict[str, np.ndarray]]
    terminated: np.ndarray  # (K,) bool
    dt: float

    def __len__(self) -> int:
        return len(self.data)

    @property
    def lengths_s(self) -> np.ndarray:
        return np.array([min((len(v) for v in ep.values()), default=0) * self.dt for ep in self.data])


def stats(values: np.ndarray, unit: str, group: str) -> dict[str, Any]:
    """Mean, std, min, max over the episodes with a number (all NaN when none has one)."""
    v = np.asarray(values, dtype=np.float64)
    finite = v[np.isfinite(v)]
    if len(finite):
        summary = [float(finite.mean()), float(finite.std()), float(finite.min()), float(finite.max())]
    else:
        summary = [float("nan")] * 4
    mean, std, low, high = summary
    return {"mean": mean, "std": std, "min": low, "max": high, "n": len(finite), "unit": unit, "group": group,
            "values": [float(x) for x in v]}


def summarize(names: Sequence[str], episodes: Episodes, spec: TaskSpec) -> dict[str, dict[str, Any]]:
    """Row label -> mean, std, min, max over the episodes (and the per-episode values)."""
    if not len(episodes):
        raise ValueError("no episodes to summarise")
    out: dict[str, dict[str, Any]] = {}
    dt = episodes.dt
    for name in names:
        if name == "fall_rate":
            out["fall_rate"] = stats(episodes.terminated.astype(np.float64), FLAG_UNITS["fall_rate"], name)
            out["episode_length"] = stats(episodes.lengths_s, FLAG_UNITS["episode_length"], name)
        elif name == "success_rate":
            rule = success_rule(spec)
            if rule is None:
                raise SpecError(None, "--metric", str(cannot_compute(name, spec)))
            flags = [rule.succeeded(ep, dt, bool(t)) for ep, t in zip(episodes.data, episodes.terminated,
                                                                       strict=True)]
            out["success_rate"] = stats(np.array(flags, dtype=np.float64), FLAG_UNITS["success_rate"], name)
        else:
            for row in rows(name):
                values = [metric_value(row.metric, ep, dt, row.params) for ep in episodes.data]
                out[row.label] = stats(np.array(values), row.unit, name)
    return out
