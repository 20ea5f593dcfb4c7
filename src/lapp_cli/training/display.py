"""The live training display: a rich panel on a terminal, one plain line per iteration elsewhere.

The preference rounds' stages (labelling, each predictor fit) show a progress bar in the panel while they
run: pairs labelled, members done, the current member's epoch and validation accuracy.  Elsewhere (a pipe,
a CI log) nothing is redrawn: a stage the loop waits for ends with one line, and a background job's stages
print nothing (its round's summary line follows when it is swapped in).

The ETA counts only what is still to come: iterations at the mean time of the recent ones (without relabel
waits), plus the relabel waits the schedule expects.  Setup, the initial labels and the initial fit happen
before the first iteration and are not in it.

Everything is printed as plain text (``markup=False``, ``Text`` cells): task names, paths and labeller
messages may hold brackets that rich would otherwise read as markup."""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

if TYPE_CHECKING:
    from lapp_cli.predictor.fitting import EpochCallback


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


def _fmt_duration(seconds: float) -> str:
    """H:MM:SS, hours past 24 included."""
    whole = int(seconds)
    return f"{whole // 3600:02d}:{whole % 3600 // 60:02d}:{whole % 60:02d}"


def _fmt_acc(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.3f}"


class Eta:
    """Time left after an iteration: the mean of the last ``window`` iterations' spans, without what they
    waited for relabel rounds, times the iterations left, plus the waits the schedule still expects.  Only
    iterations seen here count, so nothing before the first one (setup, the initial round) inflates it."""

    def __init__(self, window: int = 20) -> None:
        self.spans: deque[float] = deque(maxlen=window)

    def observe(self, info: dict[str, Any]) -> None:
        self.spans.append(max(0.0, info["iteration_s"] - info["relabel_wait_s"]))

    def seconds(self, info: dict[str, Any]) -> float | None:
        if not self.spans:
            return None
        left = info["total"] - info["iteration"] - 1
        return sum(self.spans) / len(self.spans) * left + (info["relabel_eta_s"] if left > 0 else 0.0)


class TrainDisplay:
    def __init__(self, console: Console, task: str, start_iteration: int) -> None:
        self.console = console
        self.task = task
        self.start_iteration = start_iteration
        self.clock = Eta()
        self.table: Table | None = None
        self.stages = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                               TextColumn("{task.fields[unit]}"), TextColumn("{task.fields[detail]}"),
                               TimeElapsedColumn(), console=console, auto_refresh=False)
        self.live: Live | None = (Live(console=console, refresh_per_second=4, get_renderable=self.render)
                                  if console.is_terminal else None)

    def render(self) -> RenderableType:
        """The panel: the stages running now, then the last iteration's table."""
        parts: list[RenderableType] = [self.stages] if self.stages.tasks else []
        return Group(*parts, *([self.table] if self.table is not None else []))

    def __enter__(self) -> TrainDisplay:
        if self.live is not None:
            self.live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.live is not None:
            self.live.__exit__(*exc)

    def log(self, message: str) -> None:
        self.console.print(message, markup=False, highlight=False, soft_wrap=True)

    # ------------------------------------------------------------------ a round's stages (RoundProgress)
    @contextmanager
    def labelling(self, title: str, pairs: int, foreground: bool) -> Iterator[Callable[[int, int], None]]:
        """Pairs labelled; an LLM labeller counts prompts, shown as their share of the pairs."""
        task = self.stages.add_task(title, total=pairs, unit="pairs", detail="")
        started = time.perf_counter()

        def report(done: int, total: int) -> None:
            self.stages.update(task, completed=pairs if total <= 0 else round(pairs * min(done, total) / total))

        with self._stage(task):
            yield report
        if foreground:
            self.log(f"{title}: {pairs} pairs in {time.perf_counter() - started:.1f} s")

    @contextmanager
    def fitting(self, title: str, members: int, max_epochs: int, foreground: bool) -> Iterator[EpochCallback]:
        """Members done, the epoch and validation accuracy of the member that reported last."""
        task = self.stages.add_task(title, total=members, unit="members", detail="")
        started = time.perf_counter()
        finished: dict[int, tuple[int, float]] = {}  # member: (epochs, val accuracy) of the members done

        def on_epoch(member: int, epoch: int, train: float, val: float, acc: float, stopped: bool) -> None:
            if stopped:
                finished[member] = (epoch, acc)
            at = f"done after {epoch} epochs" if stopped else f"epoch {epoch}/{max_epochs}"
            self.stages.update(task, completed=len(finished), detail=f"member {member}: {at}, val acc {_fmt_acc(acc)}")

        with self._stage(task):
            yield on_epoch
        if foreground:
            done = [finished[m] for m in sorted(finished)]
            accs = [a for _, a in done if not math.isnan(a)]
            self.log(f"{title}: {len(done)}/{members} members in {time.perf_counter() - started:.1f} s; epochs "
                     f"{', '.join(str(e) for e, _ in done)} (at most {max_epochs}); member val acc "
                     + (f"{min(accs):.3f}-{max(accs):.3f}" if accs else "-"))

    @contextmanager
    def _stage(self, task: TaskID) -> Iterator[None]:
        try:
            yield
        finally:  # also when the stage fails: its bar leaves the panel
            self.stages.remove_task(task)
            self.refresh()

    def refresh(self) -> None:
        if self.live is not None:
            self.live.refresh()

    # ------------------------------------------------------------------ iterations
    def eta(self, info: dict[str, Any]) -> str:
        seconds = self.clock.seconds(info)
        return "?" if seconds is None else _fmt_duration(seconds)

    def update(self, info: dict[str, Any]) -> None:
        self.clock.observe(info)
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
        self.table = table
        self.refresh()
