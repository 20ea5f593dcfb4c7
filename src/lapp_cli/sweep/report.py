"""`lapp report`: a sweep's evaluated trials as tables over seeds, and learning curves with seed bands.

Per task x setting (a cell): at each evaluated iteration, the mean and standard deviation over seeds of
each metric's episode mean; with a criterion, per seed the minutes of training and env steps to the first
checkpoint meeting it (a seed that never met it counts as not reached, and the median of a cell whose
median seed did not reach it is "not reached").
"""

from __future__ import annotations

import math
import statistics
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lapp_cli.spec.errors import SpecError
from lapp_cli.sweep.spec import Bound, SweepSpec
from lapp_cli.sweep.trials import SweepDir, Trial


@dataclass
class Cell:
    task: str
    setting: str
    trials: list[Trial] = field(default_factory=list)
    evals: dict[str, list[dict[str, Any]]] = field(default_factory=dict)  # trial id -> rows


def load_cells(sweep: SweepDir) -> tuple[SweepSpec, list[Cell]]:
    if not sweep.is_sweep():
        raise SpecError(sweep.path, None, "not a sweep folder (no index.json): give what `lapp sweep` wrote")
    try:
        spec = SweepSpec.model_validate(_toml(sweep.path / "sweep.toml"))
    except ValueError as exc:
        raise SpecError(sweep.path / "sweep.toml", None, f"not a sweep file ({str(exc).splitlines()[0][:80]})"
                        ) from None
    spec.sweep.name = spec.sweep.name or sweep.path.name
    cells: dict[tuple[str, str], Cell] = {}
    for trial_id in sweep.trial_ids():
        trial = sweep.load(trial_id)
        cell = cells.setdefault((trial.task, trial.setting), Cell(trial.task, trial.setting))
        cell.trials.append(trial)
        cell.evals[trial.id] = sweep.load_eval(trial.id)
    return spec, list(cells.values())


def _toml(path: Path) -> dict[str, Any]:
    from lapp_cli.spec.loader import read_toml

    if not path.is_file():
        raise SpecError(path, None, "the sweep file copy is missing")
    return read_toml(path)


def _value(row: dict[str, Any], metric: str) -> float | None:
    entry = row["metrics"].get(metric)
    value = entry.get("mean") if isinstance(entry, dict) else None
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def _mean_std(values: list[float]) -> dict[str, float]:
    return {"mean": statistics.fmean(values), "std": statistics.stdev(values) if len(values) > 1 else 0.0,
            "min": min(values), "max": max(values), "n": len(values)}


def first_meeting(rows: list[dict[str, Any]], criterion: dict[str, Bound]) -> dict[str, Any] | None:
    """The first evaluated checkpoint where every bounded metric holds (None: none did)."""
    for row in rows:
        values = {m: _value(row, m) for m in criterion}
        if all(v is not None and bound.holds(v) for (m, bound), v in zip(criterion.items(), values.values(),
                                                                        strict=True)):
            return row
    return None


def _median_reached(values: list[float | None]) -> float | None:
    """Median over all seeds, a seed that did not reach counting as infinitely slow (None: not reached)."""
    if not values:
        return None
    median = statistics.median([math.inf if v is None else v for v in values])
    return None if math.isinf(median) else median


def summarize(spec: SweepSpec, cells: list[Cell], metrics: Sequence[str] | None = None) -> dict[str, Any]:
    criterion = spec.eval.criterion
    out = []
    for cell in cells:
        names = list(metrics) if metrics else sorted({m for rows in cell.evals.values() for r in rows
                                                     for m in r["metrics"]})
        iterations = sorted({r["iteration"] for rows in cell.evals.values() for r in rows})
        points = []
        for it in iterations:
            rows = [r for rows in cell.evals.values() for r in rows if r["iteration"] == it]
            agg = {}
            for name in names:
                values = [v for r in rows if (v := _value(r, name)) is not None]
                if values:
                    agg[name] = _mean_std(values)
            points.append({"iteration": it, "seeds": len(rows), "metrics": agg})
        seeds = []
        for trial in cell.trials:
            hit = first_meeting(cell.evals[trial.id], criterion) if criterion else None
            seeds.append({"id": trial.id, "seed": trial.seed, "state": trial.state, "run": trial.run,
                          "evaluated": len(cell.evals[trial.id]),
                          "reached": None if hit is None else {k: hit.get(k) for k in ("iteration", "minutes",
                                                                                       "env_steps", "labels")}})
        entry: dict[str, Any] = {"task": cell.task, "setting": cell.setting, "seeds": seeds, "checkpoints": points}
        if criterion:
            reached = [s["reached"] for s in seeds]
            entry["to_criterion"] = {
                "reached": sum(r is not None for r in reached), "of": len(reached),
                "minutes_median": _median_reached([None if r is None else r["minutes"] for r in reached]),
                "env_steps_median": _median_reached([None if r is None else r["env_steps"] for r in reached]),
                "labels_median": _median_reached([None if r is None or r["labels"] is None else r["labels"]
                                                  for r in reached])}
        out.append(entry)
    return {"sweep": spec.sweep.name, "seeds": spec.sweep.seeds, "iterations": spec.sweep.iterations,
            "criterion": {m: b.model_dump(exclude_none=True) for m, b in criterion.items()}, "cells": out}


def _pm(stat: dict[str, float] | None) -> str:
    return "–" if stat is None else f"{stat['mean']:.3g} ± {stat['std']:.2g}"


def _steps(value: float) -> str:
    return f"{value / 1e6:.2f} M" if value >= 1e5 else f"{int(value):,}"


def markdown(summary: dict[str, Any]) -> str:
    """A summary table (the last iteration every seed of a cell reached) and one table per cell."""
    cells = summary["cells"]
    names = sorted({m for c in cells for p in c["checkpoints"] for m in p["metrics"]})
    crit = any("to_criterion" in c for c in cells)
    head = ["task", "setting", "seeds", "iteration", *names] + (["reached", "minutes (median)",
                                                                 "env steps (median)", "labels (median)"]
                                                                if crit else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in cells:
        full = [p for p in c["checkpoints"] if p["seeds"] == len(c["seeds"])]
        last = full[-1] if full else (c["checkpoints"][-1] if c["checkpoints"] else None)
        row = [c["task"], c["setting"], str(len(c["seeds"])), "–" if last is None else
               f"{last['iteration']}" + ("" if last in full else f" ({last['seeds']} seeds)")]
        row += [_pm(None if last is None else last["metrics"].get(n)) for n in names]
        if crit and "to_criterion" not in c:  # a folder without a criterion, beside one with
            row += ["–"] * 4
        elif crit:
            t = c["to_criterion"]
            row += [f"{t['reached']}/{t['of']}",
                    "not reached" if t["minutes_median"] is None else f"{t['minutes_median']:.1f}",
                    "not reached" if t["env_steps_median"] is None else _steps(t["env_steps_median"]),
                    "not reached" if t.get("labels_median") is None else f"{t['labels_median']:,.0f}"]
        lines.append("| " + " | ".join(row) + " |")
    for c in cells:
        if not c["checkpoints"]:
            continue
        lines += ["", f"**{c['task']} / {c['setting']}** (mean ± std over seeds)", "",
                  "| iteration | seeds | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 2)]
        for p in c["checkpoints"]:
            lines.append(f"| {p['iteration']} | {p['seeds']} | " + " | ".join(_pm(p["metrics"].get(n))
                                                                         for n in names) + " |")
    if crit:
        bounds = ", ".join(f"{m} {'≥ ' + format(b['min'], 'g') if 'min' in b else ''}"
                           f"{' and ' if 'min' in b and 'max' in b else ''}"
                           f"{'≤ ' + format(b['max'], 'g') if 'max' in b else ''}"
                           for m, b in summary["criterion"].items())
        lines += ["", f"Criterion: {bounds}; minutes are training time to that checkpoint, summed over resumes."]
    return "\n".join(lines) + "\n"


def metric_curve(cell: dict[str, Any], metric: str) -> tuple[list[int], Any, Any] | None:
    """(iterations, mean, [lowest, highest seed]) of a cell's metric where every seed that has it was
    evaluated: as the reward curves, on the iterations all seeds logged (a trial stopped at 253 is one seed's
    point, not the mean's). The band is the seed range, as the rewards': mean ± std would draw a fall rate
    below 0."""
    import numpy as np

    points = [p for p in cell["checkpoints"] if metric in p["metrics"]]
    if not points:
        return None
    every_seed = max(p["seeds"] for p in points)
    points = [p for p in points if p["seeds"] == every_seed]
    stats = [p["metrics"][metric] for p in points]
    return ([p["iteration"] for p in points], np.array([s["mean"] for s in stats]),
            np.array([[s["min"] for s in stats], [s["max"] for s in stats]]))


CURVE_TAGS = (("env reward per step", "reward/env_step_mean"), ("preference reward per step", "reward/pref_step_mean"))


def reward_curve(cell: dict[str, Any], tag: str,
                 scalars_of: Callable[[str | None], dict]) -> tuple[list[int], Any, Any, int] | None:
    """A logged scalar over the iterations every seed with events logged: mean, min-to-max band, and how
    many seeds that is."""
    import numpy as np

    series = [dict(zip(sc[tag][0].tolist(), sc[tag][1].tolist(), strict=True))
              for s in cell["seeds"] if tag in (sc := scalars_of(s["run"]))]
    if not series:
        return None
    steps = sorted(set.intersection(*(set(s) for s in series)))
    values = np.array([[s[i] for i in steps] for s in series]).reshape(len(series), len(steps))
    return steps, values.mean(axis=0), np.stack([values.min(axis=0), values.max(axis=0)]), len(series)


def curves(summary: dict[str, Any], path: Path, metrics: Sequence[str]) -> Path:
    """One panel per quantity, a line per cell (mean over seeds) in a band (min to max over seeds)."""

    from lapp_cli.evaluation.plots import _figure, read_scalars

    read: dict[str, dict] = {}

    def scalars_of(run: str | None) -> dict:  # each run's event files read once, not once per panel
        if run is None:
            return {}
        if run not in read:
            events = Path(run) / "events"
            read[run] = read_scalars(events) if events.is_dir() else {}
        return read[run]

    panels: list[tuple[str, str]] = [(title, tag) for title, tag in CURVE_TAGS] + [(m, "") for m in metrics]
    fig = _figure((6.0 * min(3, len(panels)), 4.2 * math.ceil(len(panels) / 3)))
    axes = fig.subplots(math.ceil(len(panels) / 3), min(3, len(panels)), squeeze=False).ravel()
    for ax, (title, tag) in zip(axes, panels, strict=False):
        ax.set_title(title)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
        for k, c in enumerate(summary["cells"]):
            label, colour = f"{c['task']} / {c['setting']}", f"C{k % 10}"  # one colour per cell in every panel
            if tag:
                curve = reward_curve(c, tag, scalars_of)
                if curve is None:
                    continue
                steps, mean, band, logged = curve
                if logged < len(c["seeds"]):  # the others' run folders are gone (a kept sweep has none)
                    label += f" ({logged} of {len(c['seeds'])} seeds)"
            else:
                curve = metric_curve(c, title)
                if curve is None:
                    continue
                steps, mean, band = curve
            if len(steps) == 0:
                continue
            ax.plot(steps, mean, label=label, color=colour)
            ax.fill_between(steps, band[0], band[1], color=colour, alpha=0.2)
        if ax.lines:
            ax.legend(fontsize=8)
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    fig.suptitle(f"sweep {summary['sweep']}: mean over seeds, band = lowest to highest seed")
    fig.savefig(path)
    return path


def load_summary(paths: Sequence[Path], metrics: Sequence[str] | None = None) -> dict[str, Any]:
    """One summary over one or more sweep folders (their cells side by side).

    A task x setting that two folders share (the same method re-run after a change, say) keeps one row
    per folder, its setting named with the folder it came from."""
    merged: dict[str, Any] | None = None
    for path in paths:
        spec, cells = load_cells(SweepDir(path))
        summary = summarize(spec, cells, metrics)
        for cell in summary["cells"]:
            cell["sweep_dir"] = str(path)
        if merged is None:
            merged = summary
        else:
            merged["cells"] += summary["cells"]
            merged["criterion"] = merged["criterion"] or summary["criterion"]
            merged["sweep"] += f", {summary['sweep']}"
    assert merged is not None
    shared = Counter((c["task"], c["setting"]) for c in merged["cells"])
    for cell in merged["cells"]:
        if shared[(cell["task"], cell["setting"])] > 1:
            cell["setting"] = f"{cell['setting']} ({cell['sweep_dir']})"
    return merged
