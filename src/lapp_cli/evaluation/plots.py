"""PNG figures of a run: the gait diagram, base height and pitch over an episode, learning curves.

Figures are drawn with matplotlib's object API on the Agg canvas (no pyplot, no display, no global state).
Learning curves come from the run's TensorBoard event files, read with tensorboard's EventAccumulator.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lapp_cli.metrics.library import unwrapped_pitch
from lapp_cli.state import FEET

DPI = 100
GAIT_SIZE = (10.0, 3.6)  # inches: 1000 x 360 px
BASE_SIZE = (10.0, 5.6)  # 1000 x 560 px
CURVES_SIZE = (13.0, 7.5)  # 1300 x 750 px


def _figure(size: tuple[float, float]) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _spans(on: np.ndarray, dt: float) -> list[tuple[float, float]]:
    """(start s, duration s) of each run of True in ``on``."""
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(s * dt, (e - s) * dt) for s, e in zip(starts, stops, strict=True)]


def gait_diagram(contacts: np.ndarray, dt: float, path: Path, title: str) -> Path:
    """One row per foot (FL FR RL RR from the top), a bar wherever the foot touches the ground."""
    fig = _figure(GAIT_SIZE)
    ax = fig.add_subplot()
    down = np.asarray(contacts) > 0.5
    colors = ("#d95f02", "#1b9e77", "#7570b3", "#e7298a")
    for row in range(len(FEET)):
        y = len(FEET) - 1 - row
        ax.broken_barh(_spans(down[:, row], dt), (y - 0.35, 0.7), facecolors=colors[row])
    ax.set_yticks(range(len(FEET)), list(reversed(FEET)))
    ax.set_xlim(0, len(down) * dt)
    ax.set_ylim(-0.6, len(FEET) - 0.4)
    ax.set_xlabel("time (s)")
    ax.set_title(f"{title} — foot contacts")
    ax.grid(axis="x", alpha=0.3)
    fig.savefig(path)
    return path


def base_motion(base_height: np.ndarray, projected_gravity: np.ndarray, dt: float, path: Path, title: str,
                target_height: float | None = None) -> Path:
    """Base height above the terrain and (unwrapped) pitch over the episode."""
    fig = _figure(BASE_SIZE)
    top, bottom = fig.subplots(2, 1, sharex=True)
    t = np.arange(len(base_height)) * dt
    top.plot(t, np.asarray(base_height).reshape(-1), color="#1f77b4")
    if target_height is not None:
        top.axhline(target_height, color="gray", linestyle="--", linewidth=1, label=f"target {target_height:g} m")
        top.legend(loc="upper right")
    top.set_ylabel("base height (m)")
    top.set_title(f"{title} — base height and pitch")
    top.grid(alpha=0.3)
    bottom.plot(t, np.degrees(unwrapped_pitch(projected_gravity)), color="#d62728")
    bottom.set_ylabel("pitch (deg, nose down +)")
    bottom.set_xlabel("time (s)")
    bottom.grid(alpha=0.3)
    fig.savefig(path)
    return path


def read_scalars(events: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Tag -> (steps, values) of every scalar in the run's event files."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
    acc.Reload()
    out = {}
    for tag in acc.Tags().get("scalars", []):
        items = acc.Scalars(tag)
        out[tag] = (np.array([e.step for e in items]), np.array([e.value for e in items], dtype=np.float64))
    return out


# (panel title, y label, tags drawn in it)
CURVES = (
    ("env reward", "r_E per step", ("reward/env_step_mean",)),
    ("preference reward", "r_p per step", ("reward/pref_step_mean",)),
    ("predictor validation accuracy", "accuracy", ("predictor/val_accuracy",)),
    ("labels (cumulative)", "pairs", ("labels/label_0", "labels/label_1", "labels/label_2", "labels/label_3")),
    ("LLM cost", "USD", ("llm/cost_usd",)),
    ("length of finished episodes", "s", ("episode/length_s",)),
)


LEGEND = {"labels/label_0": "0 first better", "labels/label_1": "1 second better", "labels/label_2": "2 equal",
          "labels/label_3": "3 incomparable"}


def learning_curves(scalars: dict[str, tuple[np.ndarray, np.ndarray]], path: Path, title: str,
                    missing: str = "not logged in this run") -> Path:
    """Six panels over PPO iterations; a panel whose tags the run did not log says ``missing``."""
    from matplotlib.ticker import MaxNLocator

    fig = _figure(CURVES_SIZE)
    axes = fig.subplots(2, 3).ravel()
    for ax, (name, ylabel, tags) in zip(axes, CURVES, strict=True):
        present = [t for t in tags if t in scalars]
        ax.set_title(name)
        if not present:
            ax.text(0.5, 0.5, missing, ha="center", va="center", transform=ax.transAxes, color="gray")
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        for tag in present:
            steps, values = scalars[tag]
            ax.plot(steps, values, marker="." if len(steps) < 30 else None, label=LEGEND.get(tag, tag.split("/")[-1]))
        if tag == "reward/pref_step_mean" and "reward/pref_step_std" in scalars:
            steps, mean = scalars[tag]
            std = scalars["reward/pref_step_std"][1]
            if len(std) == len(mean):
                ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        if tags[0].startswith("labels/"):
            steps, _ = scalars[present[0]]
            total = sum(scalars[t][1] for t in present if len(scalars[t][1]) == len(steps))
            ax.plot(steps, total, color="black", linewidth=2, label="total")
            ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.savefig(path)
    return path
