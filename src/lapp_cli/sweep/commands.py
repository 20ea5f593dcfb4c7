"""What `lapp sweep` and `lapp report` do, with plain arguments (the CLI's typer functions call these).

Every trial's task file and overrides are validated before the first one starts, so a typo in the last
setting is one error now rather than a failed trial an hour later.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from lapp_cli.io import atomic_write_text, check_writable
from lapp_cli.spec.errors import SpecError, note_line
from lapp_cli.spec.loader import resolved_dict
from lapp_cli.sweep.report import choose_metrics, curves, load_summary, markdown, requested, rich_tables
from lapp_cli.sweep.runner import (
    INTERRUPTED,
    extend,
    needs_evaluation,
    run_local,
    run_ray,
    thread_overrides,
    train_command,
)
from lapp_cli.sweep.spec import SweepSpec, dumps_sweep, load_sweep
from lapp_cli.sweep.trials import SweepDir, Trial, expand
from lapp_cli.tasks import resolve_task
from lapp_cli.training.init_from import check_fits, find_source
from lapp_cli.validate import load_task

if TYPE_CHECKING:
    from rich.console import Console

    from lapp_cli.spec.models import TaskSpec


def _say(console: Console, message: str) -> None:
    console.print(message, markup=False, highlight=False, soft_wrap=True)


def spec_digest(task_spec: TaskSpec) -> str:
    """What a trial trains, as a hash of its resolved spec: less its length (a longer sweep goes on in the same
    run) and the places of files (a moved checkout is the same trial)."""
    import hashlib

    data = resolved_dict(task_spec)
    data["train"].pop("iterations", None)
    data["train"].pop("run_dir", None)
    data["task"].pop("plugins", None)
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def check_trials(spec: SweepSpec, trials: list[Trial], file: Path) -> None:
    """Each trial's spec resolves (task found, every override valid); the warm-start source exists and fits.
    Each trial gets its spec's digest, so a trial trained before its task file changed is not mixed in."""
    problems: list[SpecError] = []
    digests: dict[tuple[str, str], str | None] = {}  # None: the cell's spec did not resolve
    for trial in trials:
        cell = (trial.task, trial.setting)
        if cell in digests:  # the seed changes nothing a spec check could catch
            trial.spec_digest = digests[cell]
            continue
        digests[cell] = None
        overrides = [*trial.overrides, *thread_overrides(spec.sweep.threads)]
        if spec.sweep.iterations:
            overrides.append(f"train.iterations={spec.sweep.iterations}")
        try:
            task_spec = load_task(resolve_task(trial.task), overrides)
            if spec.sweep.init_from:
                check_fits(find_source(spec.sweep.init_from, root=task_spec.train.run_dir), task_spec)
            trial.spec_digest = digests[cell] = spec_digest(task_spec)
        except SpecError as exc:
            problems += [SpecError(file, f"settings.{trial.setting} ({trial.task})", str(p)) for p in exc.problems]
    if problems:
        raise SpecError.many(problems)


def select(trials: list[Trial], only: str | None) -> list[Trial]:
    """The trials ``--only a,b`` names: trial ids, and settings, tasks (file stems) and seeds (``s1``), where
    names of one kind are alternatives and kinds narrow each other (``--only third_uniform,s0`` is that
    setting's seed 0; ``--only plane-ppo-s0,plane-lapp-s1`` two trials)."""
    if only is None:
        return trials
    names = [n.strip() for n in only.split(",") if n.strip()]
    kinds = {"setting": {t.setting for t in trials}, "task": {Path(t.task).stem for t in trials},
             "seed": {f"s{t.seed}" for t in trials}}
    ids = {t.id for t in trials}
    wanted: dict[str, set[str]] = {}
    for name in names:
        if name in ids:
            continue
        matches = [kind for kind, known in kinds.items() if name in known]
        if not matches:
            raise SpecError(None, "--only", f"{name!r} is no setting, task, seed (s0) or trial id of this sweep; "
                            f"settings: {', '.join(sorted(kinds['setting']))}")
        if len(matches) > 1:
            raise SpecError(None, "--only", f"{name!r} is both a {' and a '.join(matches)} of this sweep: name "
                            "the trial ids instead")
        wanted.setdefault(matches[0], set()).add(name)

    def values(trial: Trial) -> dict[str, str]:
        return {"setting": trial.setting, "task": Path(trial.task).stem, "seed": f"s{trial.seed}"}

    chosen = [t for t in trials if t.id in names
              or (wanted and all(values(t)[kind] in allowed for kind, allowed in wanted.items()))]
    if not chosen:
        raise SpecError(None, "--only", f"{only!r} selects no trial of this sweep")
    return chosen


def resolve_source(spec: SweepSpec, file: Path) -> None:
    """Every trial warm-starts from the same checkpoint, chosen once: ``latest`` and a run without a
    checkpoint become an absolute folder and its checkpoint number."""
    if spec.sweep.needs_init_from and not spec.sweep.init_from:
        raise SpecError(file, "sweep.init_from", "this sweep warm-starts every trial from a trained run: name it, "
                        "e.g. lapp sweep FILE --set 'sweep.init_from=\"runs/plane/RUN\"'")
    if spec.sweep.init_from:
        try:
            spec.sweep.init_from = find_source(spec.sweep.init_from).recorded
        except SpecError as exc:
            raise SpecError(file, "sweep.init_from", exc.message) from None


def run_sweep(file: Path, console: Console, folder: Path | None = None, ray: str | None = None,
              parallel: int | None = None, dry_run: bool = False, overrides: list[str] | None = None,
              only: str | None = None) -> int:
    spec = load_sweep(file, overrides)
    if parallel is not None:
        spec.sweep.parallel = parallel
    resolve_source(spec, file)
    trials = select(expand(spec), only)
    check_trials(spec, trials, file)
    folder = folder or Path("sweeps") / str(spec.sweep.name)
    sweep = SweepDir(folder)
    if dry_run:
        _say(console, f"{len(trials)} trials into {folder}, {spec.parallel} at a time with {spec.sweep.threads} "
             "thread(s) each" + (f" on Ray ({ray})" if ray else ""))
        for trial in trials:
            _say(console, f"  {trial.id}: " + " ".join(train_command(trial, spec, sweep.trial_dir(trial.id) / "runs",
                                                                      None)[1:]))
        return 0
    check_writable(folder, "--dir", directory=True)
    # the folder keeps the sweep as it runs: with the overrides, and the warm-start source as resolved
    as_run = dumps_sweep(spec) if overrides or spec.sweep.init_from else file.read_text(encoding="utf-8")
    trials = sweep.create(as_run, trials)
    longer = extend(spec, sweep, trials)
    unmeasured = needs_evaluation(spec, sweep, trials)
    done = sum(t.state == "evaluated" for t in trials)
    _say(console, f"sweep {spec.sweep.name}: {len(trials)} trials ({done} already evaluated) in {folder}")
    if longer:
        _say(console, f"  {len(longer)} trained to fewer than {spec.sweep.iterations} iterations: they go on "
             f"from their newest checkpoints ({', '.join(t.id for t in longer)})")
    if unmeasured:
        _say(console, f"  {len(unmeasured)} evaluated without every metric of eval.metrics: their checkpoints are "
             f"evaluated on the missing ones ({', '.join(t.id for t in unmeasured)})")

    def report(result: dict) -> None:
        lines = (result.get("error") or "").strip().splitlines()
        extra = f": {lines[-1][:200]}" if lines else ""
        _say(console, f"  {result['id']}: {result['state']}{extra}")

    try:
        results = (run_ray(spec, sweep, trials, ray, report) if ray else run_local(spec, sweep, trials, report))
    except KeyboardInterrupt:
        _say(console, f"stopped; the trials keep their checkpoints. Continue with: lapp sweep {file} --dir {folder}")
        return INTERRUPTED
    states = [r["state"] for r in results]
    _say(console, f"{states.count('evaluated')} evaluated, {states.count('failed')} failed, "
         f"{states.count('stopped')} stopped. Tables: lapp report {folder}")
    if "stopped" in states:
        return INTERRUPTED
    return 1 if "failed" in states else 0


def run_report(folders: list[Path], console: Console, json_out: bool = False, out: Path | None = None,
               metric: str | None = None, markdown_out: bool = False, checkpoints: bool = False) -> int:
    """Tables on ``console`` (rich, to its width), or Markdown (``markdown_out``) or JSON alone on its file;
    ``out`` adds report.md (every table), report.json and curves.png. What the curves leave out is a note
    on stderr."""
    if not folders:
        raise SpecError(None, "SWEEP", "give one or more sweep folders")
    if json_out and markdown_out:
        raise SpecError(None, "--markdown", "give --json or --markdown, not both: each is all that is printed")
    summary = load_summary(folders, requested(metric))
    names = choose_metrics(summary, metric)
    if json_out:
        console.file.write(json.dumps(summary) + "\n")
        console.file.flush()
    elif markdown_out:
        console.file.write(markdown(summary, names, checkpoints=checkpoints))
        console.file.flush()
    else:
        for table in rich_tables(summary, names, checkpoints=checkpoints, width=console.width):
            console.print(table)
    if out is not None:
        check_writable(out, "--out", directory=True)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "report.md", markdown(summary, names))
        atomic_write_text(out / "report.json", json.dumps(summary, indent=1))
        drawn, left_out = curves(summary, out / "curves.png", names)
        for line in left_out:
            note_line(line)
        wrote = f"wrote {out / 'report.md'}, {out / 'report.json'}" + (f", {out / 'curves.png'}" if drawn else "")
        if json_out or markdown_out:
            note_line(wrote)
        else:
            _say(console, wrote)
    return 0
