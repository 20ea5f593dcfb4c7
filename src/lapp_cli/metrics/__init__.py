"""Segment and episode metrics: ``name -> fn(segment, dt, **params) -> ndarray[batch]``.

``segment[name]`` is a numpy array (batch, T, *shape) of one state variable over T policy steps.
The scripted teacher's criteria and ``lapp eval`` both use this one registry: one definition each.
Installed packages add metrics through the ``lapp.metrics`` entry-point group (see ``lapp_cli.plugins``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from lapp_cli.metrics import library as _library  # noqa: F401  (registers the metrics)
from lapp_cli.metrics import manipulation as _manipulation  # noqa: F401  (the hands tasks' metrics)
from lapp_cli.metrics.registry import METRICS
from lapp_cli.registry import close_match
from lapp_cli.spec.errors import SpecProblem
from lapp_cli.state import reads_problems

if TYPE_CHECKING:
    from lapp_cli.spec.models import TaskSpec
    from lapp_cli.state import Family

METRICS.accept_plugins("lapp.metrics")


def problems(spec: TaskSpec, family: Family | None) -> list[SpecProblem]:
    """The metrics the teacher's criteria (metric and gate) and ``eval.success`` name: known, their
    parameters, and what they read there in the robot's family."""
    uses = [(("teacher", "criteria", crit.name, key), metric, params) for crit in spec.teacher.criteria
            for key, metric, params in (("metric", crit.metric, crit.params), ("gate", crit.gate, crit.gate_params))]
    if spec.eval.success is not None:
        uses += [(("eval", "success", "conditions", name, "metric"), cond.metric or name, cond.params)
                 for name, cond in spec.eval.success.conditions.items() if cond.enabled]
    out: list[SpecProblem] = []
    for loc, metric, params in uses:
        if metric is None:
            continue
        if metric not in METRICS:
            out.append(SpecProblem(loc, f"unknown metric {metric!r}{close_match(metric, METRICS)}"))
            continue
        entry = METRICS.get(metric)
        try:
            entry.resolve_params(params)
        except ValueError as exc:
            out.append(SpecProblem(loc, str(exc)))
        out += reads_problems(loc, f"metric {metric!r}", entry.requires, family, spec)
    return out


__all__ = ["METRICS", "problems"]
