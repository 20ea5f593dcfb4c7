"""`lapp train`: resolve the spec (or the resumed run's), create the run directory, run the Trainer.

Only one process writes a run: its lock is taken before anything is read for a resume and held until the
process is done.  A resume starts from the newest complete checkpoint and refuses a run whose checkpoint
folders are all damaged (starting over would overwrite them).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from rich.console import Console

from lapp_cli.io import check_writable
from lapp_cli.labels import LabellerError, is_llm
from lapp_cli.labels.commands import budget_warning
from lapp_cli.labels.llm import read_api_key
from lapp_cli.spec import SpecError, dumps_toml, find_file
from lapp_cli.spec.errors import error_line
from lapp_cli.spec.models import TaskSpec
from lapp_cli.spec.secrets import check_sendable
from lapp_cli.tasks import resolve_task
from lapp_cli.training.display import TrainDisplay
from lapp_cli.training.init_from import check_fits, check_readable, find_source
from lapp_cli.training.logger import check_logger_ready
from lapp_cli.training.rundir import RunDir, read_meta
from lapp_cli.validate import load_task


def _new_run(spec: TaskSpec) -> RunDir:
    run = RunDir.create(spec.train.run_dir, spec.task.name, spec.sim.seed, dumps_toml(spec))
    # The run keeps its own copy of the prompt template, so it reloads anywhere (eval, resume).
    template = find_file(spec.prompt.template, spec.source_file or Path.cwd() / "task.toml")
    if template is not None:
        target = run.path / spec.prompt.template
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(template, target)
    return run


def _say(console: Console, message: str) -> None:
    """Plain text: paths and messages may hold brackets that rich would read as markup ("[/x]")."""
    console.print(message, markup=False, highlight=False, soft_wrap=True)


def _find_resumed(task: str | None, resume: str, overrides: list[str]) -> tuple[RunDir, TaskSpec]:
    root, name = "runs", None
    if task is not None:  # `lapp train plane --resume latest`: newest run of that task
        task_spec = load_task(resolve_task(task))
        root, name = task_spec.train.run_dir, task_spec.task.name
    run = RunDir.find(resume, root=root, task=name)
    return run, load_task(run.spec_file, overrides, from_run=True)


def check_labeller_ready(spec: TaskSpec) -> None:
    """What an LLM labeller needs and can be checked offline, before any rollout: the key variable is set
    and no setting lost its credential to redaction (a resumed run's api_base)."""
    if not spec.preference.enabled or not is_llm(spec.llm.labeller):
        return
    check_sendable(spec)
    try:
        read_api_key(spec.llm)  # the key itself stays where it is: only whether it is there matters here
    except LabellerError as exc:
        raise SpecError(spec.source_file, exc.key, str(exc)) from None


def warn_over_budget(spec: TaskSpec, console: Console) -> None:
    """One line at start when the LLM bill expected of the run's schedule is over llm.max_cost_usd: where
    labelling stops and what llm.on_budget does then (a free labeller says nothing)."""
    warning = budget_warning(spec)
    if warning is not None:
        _say(console, f"warning: {warning}")


def resolve_init_source(spec: TaskSpec, console: Console | None = None) -> str:
    """``train.init_from`` as the folder and checkpoint it names now (``latest`` moves on as the source trains),
    after checking that the source's networks fit this task (a SpecError names each difference) and that its
    policy file is readable.  A damaged newest checkpoint of the source is skipped, and said on ``console``."""
    source = find_source(str(spec.train.init_from), root=spec.train.run_dir)
    if source.note and console is not None:
        _say(console, f"note: {source.run.path}: {source.note}")
    check_fits(source, spec)
    check_readable(source, spec.train.init_critic)
    return source.recorded


def run_training(task: str | None, overrides: list[str], resume: str | None, console: Console) -> int:
    if resume is not None:
        run, spec = _find_resumed(task, resume, overrides)
        check_labeller_ready(spec)
        check_logger_ready(spec)
    else:
        if task is None:
            raise SpecError(None, "TASK", "give a task name or file, or --resume RUN")
        spec = load_task(resolve_task(task), overrides)
        check_labeller_ready(spec)
        check_logger_ready(spec)
        if spec.train.init_from is not None:  # checked before a run folder exists; recorded resolved
            spec.train.init_from = resolve_init_source(spec, console)
        check_writable(spec.train.run_dir, "train.run_dir (--run-dir)", directory=True)
        run = _new_run(spec)
    with run.lock(log=lambda message: _say(console, message)):
        checkpoint = None
        if resume is not None:
            checkpoint, note = run.resume_point()  # SpecError when every checkpoint is damaged
            for stale in run.clean_temporary():
                _say(console, f"removed {stale.name}, left by a save that was killed")
            if note:
                _say(console, note)
        warn_over_budget(spec, console)
        return _train(spec, run, checkpoint, console)


def _train(spec: TaskSpec, run: RunDir, checkpoint: Path | None, console: Console) -> int:
    from lapp_cli.training.loop import LabellingFailed, Trainer, TrainingError  # why: torch, once the spec is valid

    _say(console, f"run directory: {run.path}")
    start = 0 if checkpoint is None else int(read_meta(checkpoint)["iteration"])
    display = TrainDisplay(console, spec.task.name, start)
    with display:
        trainer = Trainer(spec, run, on_iteration=display.update, log=display.log, progress=display)
        try:
            final = trainer.train(resume_from=checkpoint)
        except KeyboardInterrupt:
            _say(console, f"stopped; checkpoint written. Continue with: lapp train --resume {run.path}")
            return 130
        except LabellingFailed as exc:
            error_line(str(exc), console)
            _say(console, f"checkpoint written: {exc.checkpoint}. Once what the error says is fixed, continue "
                 f"with: lapp train --resume {run.path}")
            return 1
        except (TrainingError, LabellerError) as exc:
            error_line(str(exc), console)
            _say(console, f"the run directory keeps what was done: {run.path}")
            return 1
    _say(console, f"done: {final}")
    return 0
