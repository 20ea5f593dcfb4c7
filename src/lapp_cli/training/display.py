"""The live training display: a rich panel on a terminal, one plain line per iteration elsewhere.

Everything is printed as plain text (``markup=False``, ``Text`` cells): task names, paths and labeller
messages may hold brackets that rich would otherwise read as markup."""

from __future__ import annotations

import time
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table
from rich.text import Text


def _fmt_cost(info: dict[str, Any]) -> str:
    """Never $0 for a price nobody knows: "unknown", or the known part "+ unknown"."""
    if info["cost_known"]:
        return f"${info['cost_usd']:.4f}"
    return "cost unknown" if info["cost_usd"] == 0 else f"${info['cost_usd']:.4f} + unknown"


def _fmt_labels(info: dict[str, Any]) -> str:
    """Usable labels, then what went wrong (only when something did)."""
    text = f"labels {info['labels']}"
    shown = (("dropped", "dropped"), ("request_errors", "failed requests"), ("failed_prompts", "failed prompts"),
             ("failed_in_a_row", "failed rounds in a row"))
    problems = [f"{info[key]} {name}" for key, name in shown if info.get(key)]
    return text + (f" ({', '.join(problems)})" if problems else "")


class TrainDisplay:
    def __init__(self, console: Console, task: str, start_iteration: int) -> None:
        self.console = console
        self.task = task
        self.started = time.perf_counter()
        self.start_iteration = start_iteration
        self.live: Live | None = Live(console=console, refresh_per_second=4) if console.is_terminal else None

    def __enter__(self) -> TrainDisplay:
        if self.live is not None:
            self.live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.live is not None:
            self.live.__exit__(*exc)

    def log(self, message: str) -> None:
        self.console.print(message, markup=False, highlight=False, soft_wrap=True)

    def eta(self, info: dict[str, Any]) -> str:
        done = info["iteration"] + 1 - self.start_iteration
        left = info["total"] - info["iteration"] - 1
        if done <= 0:
            return "?"
        seconds = (time.perf_counter() - self.started) / done * left
        return time.strftime("%H:%M:%S", time.gmtime(seconds))

    def update(self, info: dict[str, Any]) -> None:
        it, total = info["iteration"] + 1, info["total"]
        relabel = "-" if info["next_relabel"] is None else (
            "running" if info["relabel_running"] else f"in {info['next_relabel']} it")
        if self.live is None:
            self.console.print(
                f"it {it}/{total}  {info['steps_per_s']:.0f} steps/s  r_E {info['env_reward']:.3f}  "
                f"r_p {info['pref_reward']:.3f}  {_fmt_labels(info)}  {_fmt_cost(info)}  "
                f"relabel {relabel}  eta {self.eta(info)}", markup=False, highlight=False, soft_wrap=True)
            return
        table = Table(title=Text(f"lapp train — {self.task}"), show_header=False, expand=False)
        for key, value in (("iteration", f"{it} / {total}"), ("env steps/s", f"{info['steps_per_s']:.0f}"),
                           ("mean env reward / step", f"{info['env_reward']:.4f}"),
                           ("mean pref reward / step", f"{info['pref_reward']:.4f} ± {info['pref_reward_std']:.4f}"),
                           ("labels so far", _fmt_labels(info).removeprefix("labels ")),
                           ("LLM cost", _fmt_cost(info)), ("next relabel", relabel),
                           ("predictor refits", str(info["refits"])), ("ETA", self.eta(info))):
            table.add_row(key, Text(value))
        self.live.update(table)
