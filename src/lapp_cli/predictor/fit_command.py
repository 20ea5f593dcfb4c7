"""``lapp fit``: train the reward ensemble on a labelled pair file, show progress, print the member table.

Kept free of torch at import time (the CLI imports this module to build its command list).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from lapp_cli.io import check_writable
from lapp_cli.pairs import PairSet
from lapp_cli.spec.errors import SpecError
from lapp_cli.state import schema_for

if TYPE_CHECKING:
    from rich.console import Console

    from lapp_cli.predictor.report import FitReport
    from lapp_cli.spec.models import TaskSpec


def default_out_dir(labels_path: Path) -> Path:
    return labels_path.parent / f"{labels_path.stem}.predictor"


def member_table(report: FitReport) -> Table:
    table = Table(title=f"{report.mode} fit, {report.n_train} train / {report.n_val} validation pairs, "
                        f"{report.seconds:.1f} s")
    for name in ("member", "epochs", "stop", "train loss", "val loss", "val acc", "kept"):
        table.add_column(name, justify="right")
    for m in report.members:
        table.add_row(str(m.index), str(m.epochs), "alpha" if m.stopped_early else "n_max",
                      f"{m.train_loss:.4f}", f"{m.val_loss:.4f}", f"{m.val_accuracy:.3f}",
                      "[green]yes[/]" if m.kept else "")
    return table


def run_fit(task_spec: TaskSpec, labels_path: str | Path, out_dir: str | Path | None, console: Console, *,
            seed: int | None = None, group_size: int | None = None) -> FitReport:
    """Fit the ensemble described by ``task_spec.preference`` on ``labels_path``; save it to ``out_dir``
    (default: ``<labels>.predictor/`` next to the labels file).  Returns the fit report.

    The output folder is checked before the fit, so minutes of training are never lost to a bad path;
    paths are printed as plain text (escaped), never as rich markup."""
    from lapp_cli.predictor.fitting import fit_pairs  # why: torch, once the paths are known to be good

    labels_path = Path(labels_path)
    out = Path(out_dir) if out_dir is not None else default_out_dir(labels_path)
    check_writable(out, "--out", directory=True)
    pairs = PairSet.load(labels_path)
    usable = int(pairs.labelled.sum())
    pref = task_spec.preference
    console.print(f"[bold]fit[/] {pref.predictor} (seq_len {pref.seq_len}, {pref.layers} layers, "
                  f"{pref.embed_dim} dims, {pref.heads} heads) on {usable} of {len(pairs)} pairs from "
                  f"{escape(str(labels_path))}; {pref.ensemble_size} members, keep {pref.keep}")
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[losses]}"), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=False) as progress:
        bars = [progress.add_task(f"member {i}", total=pref.n_max, losses="")
                for i in range(pref.ensemble_size)]

        def on_epoch(member: int, epoch: int, train: float, val: float, acc: float, stopped: bool) -> None:
            note = f"train {train:.3f} val {val:.3f} val acc {acc:.3f}" + (" stopped" if stopped else "")
            progress.update(bars[member], completed=epoch, losses=note)
            if stopped:
                progress.update(bars[member], total=epoch)

        reward, report = fit_pairs(pairs, pref, task_spec.state, task_spec.observation,
                                   schema_for(task_spec.sim.robot),
                                   seed=task_spec.sim.seed if seed is None else seed,
                                   group_size=group_size, on_epoch=on_epoch)
    try:
        reward.save(out)
    except OSError as exc:  # the folder changed under us (disk full, replaced by a file) after the check
        raise SpecError(out, "--out", f"cannot write the predictor ({exc.strerror or type(exc).__name__})") from None
    console.print(member_table(report))
    console.print(f"validation accuracy of the kept ensemble ({', '.join(map(str, report.kept))}): "
                  f"[bold]{report.val_accuracy:.3f}[/] on {report.n_val} pairs; saved to {escape(str(out))}")
    return report
