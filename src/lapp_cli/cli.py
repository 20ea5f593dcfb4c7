"""The `lapp` command line.  Parses arguments, loads the spec, calls one function per command.

Heavy libraries (torch, mujoco, litellm) are imported inside the commands that need them, so that
`lapp --help` and `lapp tasks ...` stay fast.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from lapp_cli import __version__
from lapp_cli.spec.errors import SpecError

app = typer.Typer(
    name="lapp",
    help="Teach legged robots behaviours from language: LLM-assisted preference prediction (LAPP).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
)
tasks_app = typer.Typer(help="List, show and validate task files.", no_args_is_help=True)
app.add_typer(tasks_app, name="tasks")


def _console(stderr: bool = False):  # rich is imported lazily
    from rich.console import Console

    return Console(stderr=stderr, highlight=False)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"lapp {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: Annotated[bool | None, typer.Option("--version", callback=_version, is_eager=True,
                                                 help="Print the version and exit.")] = None,
) -> None:
    """lapp: preference-based RL from language instructions."""


@tasks_app.command("list")
def tasks_list() -> None:
    """List the task files found in $LAPP_TASKS_DIR, ./tasks or the shipped tasks folder."""
    from rich.table import Table

    from lapp_cli.spec.loader import load_raw
    from lapp_cli.tasks import list_tasks

    table = Table("task", "file", "terrain", "description")
    for path in list_tasks():
        raw = load_raw(path)
        info = raw.get("task", {})
        terrain = raw.get("sim", {}).get("terrain", {}).get("type", "plane")
        table.add_row(info.get("name", path.stem), str(path), terrain, info.get("description", ""))
    _console().print(table)


@tasks_app.command("show")
def tasks_show(
    task: Annotated[str, typer.Argument(help="Task name (e.g. plane) or path to a task TOML.")],
    resolved: Annotated[bool, typer.Option("--resolved", help="Print the fully resolved TOML "
                                           "(extends merged, defaults filled, secrets redacted).")] = False,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Override KEY=VALUE (TOML value).")] = None,
) -> None:
    """Show a task: a summary, or the resolved spec that a run would save."""
    from lapp_cli.spec import dumps_toml, load_task
    from lapp_cli.tasks import resolve_task

    spec = load_task(resolve_task(task), set_ or [])
    if resolved:
        typer.echo(dumps_toml(spec), nl=False)
        return
    from rich.table import Table

    console = _console()
    console.print(f"[bold]{spec.task.name}[/bold] — {spec.task.description}")
    sim = spec.sim
    console.print(f"backend {sim.backend}, robot {sim.robot}, terrain {sim.terrain.type}, {sim.num_envs} envs, "
                  f"policy dt {sim.policy_dt:g} s, episode {sim.episode_length_s:g} s")
    pref = spec.preference
    console.print(f"labeller {spec.llm.labeller}; preference "
                  + (f"{pref.predictor} seq_len {pref.seq_len}, beta {pref.beta:g}, "
                     f"M={pref.ensemble_size} keep {pref.keep}" if pref.enabled else "disabled"))
    table = Table("reward term", "weight", "parameters")
    for name, term in spec.reward.items():
        table.add_row(name, f"{term.weight:g}", ", ".join(f"{k}={v}" for k, v in term.params.items()))
    console.print(table)
    console.print("LLM sees: " + ", ".join(v.name for v in spec.state.llm))
    console.print("predictor sees: " + ", ".join(spec.state.predictor))


@tasks_app.command("validate")
def tasks_validate(
    files: Annotated[list[Path], typer.Argument(help="Task TOML files.")],
) -> None:
    """Validate task files; exit 2 on the first file with a problem, naming the file and key."""
    from lapp_cli.spec import load_task

    bad = 0
    for path in files:
        try:
            load_task(path)
        except SpecError as exc:
            _console(stderr=True).print(f"[red]error[/red]: {exc}", soft_wrap=True)
            bad += 1
        else:
            _console().print(f"[green]ok[/green] {path}")
    if bad:
        raise typer.Exit(2)


def main() -> None:
    try:
        app()
    except SpecError as exc:
        _console(stderr=True).print(f"[red]error[/red]: {exc}", soft_wrap=True)
        sys.exit(2)
