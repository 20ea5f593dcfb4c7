"""`lapp report`: a sweep's evaluated trials as tables over seeds, and learning curves with seed bands.

Per task x setting (a cell): at each evaluated iteration, the mean and standard deviation over seeds of
each metric's episode mean; with a criterion, per seed the minutes of training and env steps to the first
checkpoint meeting it (a seed that never met it counts as not reached, and the median of a cell whose
median seed did not reach it is "not reached").

What is shown by default comes from the sweep file: the metrics its [eval] names one by one, speed error,
foot slip and falls, and its [eval.criterion]'s. Headers and axes carry each metric's unit, declared with the
metric (``lapp_cli.metrics``; the eval flags' in ``lapp_cli.evaluation.metrics``). Only the kept JSON is
read, and the Markdown depends on nothing but the folders: the docs embed it (``docs_tables``).
"""

from __future__ import annotations

import math
import statistics
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lapp_cli.evaluation.metrics import rows, unit_of
from lapp_cli.evaluation.plots import _figure, read_scalars
from lapp_cli.spec.errors import SpecError
from lapp_cli.spec.loader import read_toml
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
            "criterion": {m: b.model_dump(exclude_none=True) for m, b in criterion.items()},
            "eval_metrics": list(spec.eval.metrics), "cells": out}


# The quantities a legged sweep is judged on (speed, slip, falls): shown beside the sweep's own metrics and its
# criterion's wherever the sweep evaluated them.
CORE = ("velocity_error", "foot_slip", "fall_rate")


def measured(summary: dict[str, Any]) -> list[str]:
    """Every metric some evaluated checkpoint has, sorted."""
    return sorted({m for c in summary["cells"] for p in c["checkpoints"] for m in p["metrics"]})


def default_metrics(summary: dict[str, Any]) -> list[str]:
    """What the sweep file says it is about: the metrics its [eval] names one by one (the task's own, such as
    sync_error or cadence, rather than the groups velocity_tracking and gait), then speed error, foot slip and
    falls, then the rest of its [eval.criterion]; of those, what some checkpoint has."""
    own = [rows(n)[0].label for n in summary.get("eval_metrics", []) if n != "all" and len(rows(n)) == 1]
    have = set(measured(summary))
    return [m for m in dict.fromkeys([*(m for m in own if m not in CORE), *CORE, *summary["criterion"]])
            if m in have]


def requested(metric: str | None) -> list[str] | None:
    """The eval rows ``--metric a,b`` names, as the sweep file's [eval] names them (``velocity_tracking`` is
    ``velocity_error`` and ``forward_velocity``); None for every one (no ``--metric``, or ``all``)."""
    names = [n.strip() for n in (metric or "").split(",") if n.strip()]
    if not names or "all" in names:
        return None
    return list(dict.fromkeys(r.label for n in names for r in rows(n)))


def choose_metrics(summary: dict[str, Any], metric: str | None) -> list[str]:
    """The columns and panels: those ``--metric`` names (``all``: every measured one), or the defaults.
    SpecError for a name no checkpoint has."""
    if metric is None:
        return default_metrics(summary)
    have = measured(summary)
    out: list[str] = []
    for name in (n.strip() for n in metric.split(",")):
        if not name:
            continue
        labels = have if name == "all" else [r.label for r in rows(name) if r.label in have]
        if not labels:
            raise SpecError(None, "--metric", f"no evaluated checkpoint has {name!r}; these have: "
                            f"{', '.join(have) or 'none (nothing is evaluated yet)'}")
        out += [m for m in labels if m not in out]
    return out


def header(label: str) -> str:
    """A column's or axis' name: the quantity and its unit, e.g. "touchdown rate FL (1/s)"."""
    unit = unit_of(label)
    return label.replace("_", " ") + (f" ({unit})" if unit else "")


def _pm(stat: dict[str, float] | None) -> str:
    """mean ± std over seeds; one seed's value alone (its std of 0 would read as agreement)."""
    if stat is None:
        return "–"
    return f"{stat['mean']:.3g}" + ("" if stat.get("n", 2) == 1 else f" ± {stat['std']:.2g}")


def _steps(value: float) -> str:
    return f"{value / 1e6:.2f} M" if value >= 1e5 else f"{int(value):,}"


TO_CRITERION = ("reached criterion", "minutes to criterion (median)", "env steps to criterion (median)",
                "labels to criterion (median)")


def _last(cell: dict[str, Any]) -> dict[str, Any] | None:
    """The last checkpoint every seed was evaluated at (else the last one any was)."""
    full = [p for p in cell["checkpoints"] if p["seeds"] == len(cell["seeds"])]
    return full[-1] if full else (cell["checkpoints"][-1] if cell["checkpoints"] else None)


def summary_table(summary: dict[str, Any], names: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """(header, rows): per task x setting, each metric at its last checkpoint and the time to the criterion."""
    cells = summary["cells"]
    crit = any("to_criterion" in c for c in cells)
    head = ["task", "setting", "seeds", "at iteration", *(header(n) for n in names), *(TO_CRITERION if crit else ())]
    rows = []
    for c in cells:
        last = _last(c)
        row = [c["task"], c["setting"], str(len(c["seeds"])), "–" if last is None else
               f"{last['iteration']}" + ("" if last["seeds"] == len(c["seeds"]) else f" ({last['seeds']} seeds)")]
        row += [_pm(None if last is None else last["metrics"].get(n)) for n in names]
        if crit and "to_criterion" not in c:  # a folder without a criterion, beside one with
            row += ["–"] * len(TO_CRITERION)
        elif crit:
            t = c["to_criterion"]
            row += [f"{t['reached']}/{t['of']}",
                    "not reached" if t["minutes_median"] is None else f"{t['minutes_median']:.1f}",
                    "not reached" if t["env_steps_median"] is None else _steps(t["env_steps_median"]),
                    "not reached" if t.get("labels_median") is None else f"{t['labels_median']:,.0f}"]
        rows.append(row)
    return head, rows


def checkpoint_table(cell: dict[str, Any], names: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """(header, rows): a cell's metrics at each evaluated checkpoint."""
    return (["iteration", "seeds", *(header(n) for n in names)],
            [[str(p["iteration"]), str(p["seeds"]), *(_pm(p["metrics"].get(n)) for n in names)]
             for p in cell["checkpoints"]])


def _bound(bound: dict[str, float]) -> str:
    return " and ".join(f"{op} {bound[key]:g}" for key, op in (("min", "≥"), ("max", "≤")) if key in bound)


def caption(summary: dict[str, Any]) -> str:
    text = "Mean ± std over seeds at the last iteration every seed was evaluated at."
    if summary["criterion"]:
        bounds = ", ".join(f"{m} {_bound(b)}" for m, b in summary["criterion"].items())
        text += (f" Criterion: {bounds}; minutes are training time to the first checkpoint meeting it, summed over "
                 "resumes (a seed that never met it counts as slower than any that did).")
    return text


def _cell_title(cell: dict[str, Any]) -> str:
    return f"{cell['task']} / {cell['setting']}"


def _md_table(head: list[str], rows: list[list[str]]) -> list[str]:
    def line(values: list[str]) -> str:
        return "| " + " | ".join(v.replace("|", "\\|") for v in values) + " |"

    return [line(head), "|" + "---|" * len(head), *(line(r) for r in rows)]


def markdown(summary: dict[str, Any], names: Sequence[str] | None = None, checkpoints: bool = True) -> str:
    """The summary table and its caption, then (``checkpoints``) one table per cell over its checkpoints.
    Nothing in it depends on when or where it is made: the same folders give the same bytes."""
    names = measured(summary) if names is None else list(names)
    lines = [*_md_table(*summary_table(summary, names)), "", caption(summary)]
    for c in summary["cells"] if checkpoints else ():
        if c["checkpoints"]:
            lines += ["", f"**{_cell_title(c)}** (mean ± std over seeds)", "", *_md_table(*checkpoint_table(c, names))]
    return "\n".join(lines) + "\n"


def _groups(widths: list[int], room: int) -> list[list[int]]:
    """Consecutive column indices packed into groups that fit ``room`` characters (one column at least)."""
    groups: list[list[int]] = [[]]
    used = 0
    for k, w in enumerate(widths):
        if groups[-1] and used + w + 3 > room:
            groups.append([])
            used = 0
        groups[-1].append(k)
        used += w + 3  # the column's padding and separator
    return groups


def rich_tables(summary: dict[str, Any], names: Sequence[str], checkpoints: bool = False, width: int = 80
                ) -> list[Any]:
    """The tables of ``markdown`` for a terminal ``width`` wide: the summary turned (a row per quantity, a
    column per task x setting), and any table wider than the terminal cut into several with the same rows."""
    from rich import box
    from rich.table import Table
    from rich.text import Text

    def table(head: list[str], rows: list[list[str]], keys: int, title: str | None = None) -> list[Table]:
        """``head``/``rows`` as tables that fit: the first ``keys`` columns in each, the others shared out."""
        def fit(k: int) -> int:
            return max(max((len(r[k]) for r in rows), default=0), min(len(head[k]), 24))

        room = width - sum(fit(k) + 3 for k in range(keys))
        out = []
        for group in _groups([fit(k) for k in range(keys, len(head))], room):
            cols = [*range(keys), *(keys + k for k in group)]
            t = Table(box=box.SIMPLE_HEAD, title=title if not out else None, title_justify="left", pad_edge=False)
            for k in cols:
                t.add_column(head[k], overflow="fold", justify="left" if k < keys else "right")
            for row in rows:
                t.add_row(*(row[k] for k in cols))
            out.append(t)
        return out

    head, rows = summary_table(summary, names)
    turned = [["", *(_cell_title(c) for c in summary["cells"])],
              [[field, *(row[k] for row in rows)] for k, field in enumerate(head) if k >= 2]]
    shown: list[Any] = [*table(*turned, keys=1), Text(caption(summary))]
    for c in summary["cells"] if checkpoints else ():
        if c["checkpoints"]:
            shown += table(*checkpoint_table(c, names), keys=2, title=f"{_cell_title(c)} (mean ± std over seeds)")
    return shown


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


# (panel title, y axis, TensorBoard tag)
CURVE_TAGS = (("env reward", "r_E per env step", "reward/env_step_mean"),
              ("preference reward", "r_p per env step", "reward/pref_step_mean"))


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


@dataclass
class Panel:
    title: str
    ylabel: str
    series: list[tuple[int, str, Any, Any, Any]]  # (cell index, legend label, iterations, mean, band)
    bound: dict[str, float] = field(default_factory=dict)  # the criterion's, drawn dashed
    fraction: bool = False  # a share (of episodes, of steps): drawn on 0..1


def panels(summary: dict[str, Any], metrics: Sequence[str],
           scalars_of: Callable[[str | None], dict]) -> tuple[list[Panel], list[str]]:
    """The panels with something to draw, and one line per reason others were left out."""
    out: list[Panel] = []
    no_events: list[str] = []
    for title, ylabel, tag in CURVE_TAGS:
        series = []
        for k, c in enumerate(summary["cells"]):
            curve = reward_curve(c, tag, scalars_of)
            if curve is not None and len(curve[0]):
                steps, mean, band, logged = curve
                partial = f" ({logged} of {len(c['seeds'])} seeds)" if logged < len(c["seeds"]) else ""
                series.append((k, _cell_title(c) + partial, steps, mean, band))
        if series:
            out.append(Panel(title, ylabel, series))
        else:
            no_events.append(title)
    notes = [f"left out of the curves: {', '.join(no_events)} (no trial's run folder with TensorBoard events is "
             "left; the kept results/ folders keep eval.json only)"] if no_events else []
    for metric in metrics:
        series = [(k, _cell_title(c), *curve) for k, c in enumerate(summary["cells"])
                  if (curve := metric_curve(c, metric)) is not None and len(curve[0])]
        if series:
            out.append(Panel(metric, header(metric), series, summary["criterion"].get(metric, {}),
                             unit_of(metric).startswith("fraction of")))
        else:
            notes.append(f"left out of the curves: {metric} (no checkpoint of any trial has it)")
    return out, notes


def event_scalars() -> Callable[[str | None], dict]:
    """A trial's run folder -> its TensorBoard scalars ({} when gone), each folder read once."""
    read: dict[str, dict] = {}

    def scalars_of(run: str | None) -> dict:
        if run is None:
            return {}
        if run not in read:
            events = Path(run) / "events"
            read[run] = read_scalars(events) if events.is_dir() else {}
        return read[run]

    return scalars_of


def figure(summary: dict[str, Any], metrics: Sequence[str],
           scalars_of: Callable[[str | None], dict] | None = None) -> tuple[Any, list[str]]:
    """One panel per quantity with data, a line per cell (mean over seeds) in a band (min to max over seeds),
    every axis named with its unit; None when no panel has data. And one line per panel left out."""
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    shown, notes = panels(summary, metrics, scalars_of or event_scalars())
    if not shown:
        return None, notes
    cols = {4: 2, 7: 4, 8: 4}.get(len(shown), min(3, len(shown)))  # the fewest empty places
    fig = _figure((5.2 * cols, 3.6 * math.ceil(len(shown) / cols) + 0.6))
    axes = fig.subplots(math.ceil(len(shown) / cols), cols, squeeze=False).ravel()
    for ax, panel in zip(axes, shown, strict=False):
        ax.set_title(panel.title)
        ax.set_xlabel("PPO iteration")
        ax.set_ylabel(panel.ylabel)
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        for k, label, steps, mean, band in panel.series:
            colour = f"C{k % 10}"  # one colour per cell in every panel
            ax.plot(steps, mean, color=colour, label=label, marker="." if len(steps) < 30 else None)
            ax.fill_between(steps, band[0], band[1], color=colour, alpha=0.2)
        for op, value in (("≥", panel.bound.get("min")), ("≤", panel.bound.get("max"))):
            if value is not None:
                ax.axhline(value, color="0.35", linestyle="--", linewidth=1)
                ax.annotate(f"criterion {op} {value:g}", (1, value), xycoords=("axes fraction", "data"),
                            ha="right", va="bottom", fontsize=8, color="0.35")
        if panel.fraction:
            ax.set_ylim(-0.03, 1.03)
        if any(label != _cell_title(summary["cells"][k]) for k, label, *_ in panel.series):
            ax.legend(fontsize=8)  # the seeds a reward curve has, where some run folders are gone
    for ax in axes[len(shown):]:
        ax.set_visible(False)
    cells = summary["cells"]
    fig.legend([Line2D([], [], color=f"C{k % 10}") for k in range(len(cells))], [_cell_title(c) for c in cells],
               loc="outside lower center", ncols=min(cols + 1, len(cells)), fontsize=9, frameon=False)
    fig.suptitle(f"sweep {summary['sweep']}: mean over seeds, band = lowest to highest seed")
    return fig, notes


def curves(summary: dict[str, Any], path: Path, metrics: Sequence[str]) -> tuple[bool, list[str]]:
    """``figure`` as a PNG at ``path``: whether it was written (not when no panel has data), and what was left
    out."""
    fig, notes = figure(summary, metrics)
    if fig is None:
        return False, [*notes, f"{path} not written: no panel has data"]
    fig.savefig(path)
    return True, notes


def load_summary(paths: Sequence[Path], metrics: Sequence[str] | None = None, root: Path | None = None
                 ) -> dict[str, Any]:
    """One summary over one or more sweep folders (their cells side by side); ``root``: where relative paths
    start (default: the working folder), the paths as given naming the folders.

    A task x setting that two folders share (the same method re-run after a change, say) keeps one row
    per folder, its setting named with the folder it came from."""
    merged: dict[str, Any] | None = None
    for path in paths:
        spec, cells = load_cells(SweepDir(path if root is None else root / path))
        summary = summarize(spec, cells, metrics)
        for cell in summary["cells"]:
            cell["sweep_dir"] = str(path)
        if merged is None:
            merged = summary
        else:
            merged["cells"] += summary["cells"]
            merged["criterion"] = merged["criterion"] or summary["criterion"]
            merged["eval_metrics"] = list(dict.fromkeys([*merged["eval_metrics"], *summary["eval_metrics"]]))
            merged["sweep"] += f", {summary['sweep']}"
    assert merged is not None
    shared = Counter((c["task"], c["setting"]) for c in merged["cells"])
    for cell in merged["cells"]:
        if shared[(cell["task"], cell["setting"])] > 1:
            cell["setting"] = f"{cell['setting']} ({cell['sweep_dir']})"
    return merged
