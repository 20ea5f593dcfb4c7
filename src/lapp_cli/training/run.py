"""`lapp train`: resolve the spec (or the resumed run's), create the run directory, run the Trainer."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from rich.console import Console

from lapp_cli.spec import SpecError, dumps_toml, find_file, load_task
from lapp_cli.spec.models import TaskSpec
from lapp_cli.training.rundir import RunDir


def _new_run(spec: TaskSpec) -> RunDir:
    run = RunDir.create(spec.train.run_dir, spec.task.name, spec.sim.seed, dumps_toml(spec))
    # The run keeps its own copy of the prompt template, so it reloads anywhere (eval, resume).
    template = find_file(spec.prompt.template, Path(spec._source))  # type: ignore[attr-defined]
    if template is not None:
        target = run.path / spec.prompt.template
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(template, target)
    return run


def run_training(task: str | None, overrides: list[str], resume: str | None, console: Console) -> int:
    from lapp_cli.tasks import resolve_task

    checkpoint = None
    if resume is not None:
        root = "runs"
        if task is not None:  # `lapp train plane --resume latest`: newest run of that task
            root = load_task(resolve_task(task)).train.run_dir
        run = RunDir.find(resume, root=root, task=None if task is None else load_task(resolve_task(task)).task.name)
        spec = load_task(run.spec_file, overrides)
        checkpoint = run.latest_checkpoint()
    else:
        if task is None:
            raise SpecError(None, "TASK", "give a task name or file, or --resume RUN")
        spec = load_task(resolve_task(task), overrides)
        run = _new_run(spec)

    import torch  # noqa: F401  (heavy imports start here, after the spec is known to be valid)

    from lapp_cli.labels import LabellerError
    from lapp_cli.training.display import TrainDisplay
    from lapp_cli.training.loop import Trainer, TrainingError

    console.print(f"run directory: {run.path}", soft_wrap=True)
    start = 0 if checkpoint is None else int(json.loads((checkpoint / "meta.json").read_text())["iteration"])
    display = TrainDisplay(console, spec.task.name, start)
    with display:
        trainer = Trainer(spec, run, on_iteration=display.update, log=display.log)
        try:
            final = trainer.train(resume_from=checkpoint)
        except KeyboardInterrupt:
            console.print(f"stopped; checkpoint written. Continue with: lapp train --resume {run.path}", soft_wrap=True)
            return 130
        except (TrainingError, LabellerError) as exc:
            console.print(f"[red]error[/red]: {exc}", soft_wrap=True)
            console.print(f"the run directory keeps what was done: {run.path}", soft_wrap=True)
            return 1
    console.print(f"done: {final}", soft_wrap=True)
    return 0
