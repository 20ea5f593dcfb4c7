"""The `lapp` command line.  Parses arguments, loads the spec, calls one function per command.

Heavy libraries (torch, mujoco, litellm) are imported inside the commands that need them, so that
`lapp --help` and `lapp tasks ...` stay fast.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Annotated, Any

import typer
from typer.core import TyperArgument, TyperCommand, TyperGroup, TyperOption

from lapp_cli import __version__
from lapp_cli.io import check_writable
from lapp_cli.spec.errors import SpecError, error_line
from lapp_cli.tasks import find_tasks, resolve_task

# --- help as a Click user reads it ------------------------------------------------------------------------
# Typer prints Python types beside every parameter (`--seed <int>`, `--json <bool>`, `{run}` in the usage
# line).  These classes print Click's forms instead: a word for the value (`--seed N`), nothing after a flag,
# `RUN` / `[TASK]` / `FILE...` in the usage line, and a default given in words without parentheses.

_VALUE_WORDS = {int: "INTEGER", float: "FLOAT", str: "TEXT", Path: "PATH"}  # Click's, where none is given


class _Argument(TyperArgument):
    @property
    def display_name_raw(self) -> str:  # also what "Missing argument 'RUN'" says
        return self.metavar or (self.name or "").upper()

    def display_type_rich(self, ctx: Any) -> str | None:
        return None

    def _rich_display_name(self) -> str:
        return self.display_name_raw + ("..." if self.nargs != 1 else "")

    def _usage_display_name(self) -> str:
        name = self.display_name_raw if self.required else f"[{self.display_name_raw}]"
        return name + ("..." if self.nargs != 1 else "")


class _Option(TyperOption):
    def display_type_rich(self, ctx: Any) -> str | None:
        if self.is_flag or self.count:
            return None
        if self.metavar is not None:
            return self.metavar
        desc = self.type_descriptor
        if desc.is_path:
            return "PATH"
        annotation = desc.annotation
        element = getattr(annotation, "__args__", (annotation,))[0] if desc.is_list else annotation
        return _VALUE_WORDS.get(element, "VALUE")

    def _get_default_string(self, *, ctx: Any, show_default_is_str: bool, default_value: Any) -> str:
        if show_default_is_str:  # "the task's sim.seed", not "(the task's sim.seed)"
            return str(self.show_default)
        return super()._get_default_string(ctx=ctx, show_default_is_str=False, default_value=default_value)


def _plain_params(params: list[Any]) -> list[Any]:
    for param in params:  # Typer builds its own parameter objects: they take our display methods
        if type(param) is TyperArgument:
            param.__class__ = _Argument
        elif type(param) is TyperOption:
            param.__class__ = _Option
    return params


class _Command(TyperCommand):
    def get_params(self, ctx: Any) -> list[Any]:  # help, usage and parsing all ask here (the help option too)
        return _plain_params(super().get_params(ctx))


class _Group(TyperGroup):
    def get_params(self, ctx: Any) -> list[Any]:
        return _plain_params(super().get_params(ctx))


class _Typer(typer.Typer):
    def command(self, *args: Any, **kwargs: Any) -> Any:
        kwargs.setdefault("cls", _Command)
        return super().command(*args, **kwargs)


app = _Typer(
    name="lapp",
    help="Teach legged robots behaviours from language: LLM-assisted preference prediction (LAPP).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
    cls=_Group,
    context_settings={"help_option_names": ["-h", "--help"]},  # subcommands inherit it
)
tasks_app = _Typer(help="List, show and validate task files; print their schema.", no_args_is_help=True,
                   cls=_Group)
app.add_typer(tasks_app, name="tasks")
zoo_app = _Typer(help="Pretrained policies shipped with lapp: list them, show a card, add one from a run. Use one "
                 "wherever a run goes: zoo:NAME.", no_args_is_help=True, cls=_Group)
app.add_typer(zoo_app, name="zoo")

_SET_HELP = "Override a key of the task (a TOML value, e.g. sim.num_envs=8); repeatable."
_KV = "KEY=VALUE"
_LLM_HELP = "Labeller: scripted, replay:FILE or a litellm model (llm.labeller)."


def _task(key: str) -> str:
    """The default of a flag that overrides a task key: what the task file says."""
    return f"the task's {key}"


def _console(stderr: bool = False):  # rich is imported lazily
    from rich.console import Console

    return Console(stderr=stderr, highlight=False)


def _commands() -> Any:
    from lapp_cli import commands  # why: `lapp --help` imports neither pydantic's models nor numpy

    return commands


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
    """List every task name, the file it resolves to and where that is: $LAPP_TASKS_DIR, local or shipped.

    Looked up in $LAPP_TASKS_DIR, ./tasks (local), then the shipped tasks: the first name found wins.
    A name that hides the same name further down says so in its source column."""
    from rich.table import Table
    from rich.text import Text

    cmd = _commands()

    table = Table("task", "source")
    table.add_column("file", overflow="fold")  # folded over lines, never cut: it is what you would open
    table.add_column("terrain")
    table.add_column("description")
    for task in find_tasks().values():
        try:
            raw = cmd.load_raw(task.path)
        except SpecError as exc:  # one bad file is shown in its row; the others are still listed
            terrain, description = "?", f"cannot read: {exc.message}"
        else:
            sim = raw.get("sim") if isinstance(raw.get("sim"), dict) else {}
            terrain_table = sim.get("terrain") if isinstance(sim.get("terrain"), dict) else {}
            info = raw.get("task") if isinstance(raw.get("task"), dict) else {}
            terrain, description = str(terrain_table.get("type", "plane")), str(info.get("description", ""))
        source = task.source + "".join(f", shadows {hidden}" for hidden in task.shadows)
        table.add_row(Text(task.name), Text(source), Text(str(task.path)), Text(terrain), Text(description))
    _console().print(table)


@tasks_app.command("show")
def tasks_show(
    task: Annotated[str, typer.Argument(metavar="TASK", help="Task name (e.g. plane) or path to a task TOML.")],
    resolved: Annotated[bool, typer.Option("--resolved", help="Print the fully resolved TOML "
                                           "(extends merged, defaults filled, secrets redacted).")] = False,
    set_: Annotated[list[str] | None, typer.Option("--set", metavar=_KV, help=_SET_HELP)] = None,
) -> None:
    """Show a task: a summary, or the resolved spec that a run would save."""
    cmd = _commands()

    spec = cmd.load_task(resolve_task(task), set_ or [])
    if resolved:
        typer.echo(cmd.dumps_toml(spec), nl=False)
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


@tasks_app.command("schema")
def tasks_schema(
    section: Annotated[str | None, typer.Argument(metavar="SECTION", help="Only keys under this dotted prefix "
                                                  "(e.g. teacher, state.llm, sim.terrain).")] = None,
) -> None:
    """Every key a task file can hold: dotted key, type, default and description."""
    from rich.table import Table
    from rich.text import Text

    cmd = _commands()

    rows = cmd.schema_rows()
    if section:
        prefix = section.strip(".")
        rows = [r for r in rows if r[0] == prefix or r[0].startswith(prefix + ".")]
        if not rows:
            tops = sorted({r[0].split(".")[0] for r in cmd.schema_rows()})
            raise SpecError(None, "SECTION", f"no key under {section!r}; sections: {', '.join(tops)}")
    console = _console()
    key_width = min(44, max(len(r[0]) for r in rows))
    table = Table()
    if console.width >= key_width + 90:  # room for four columns and a readable description
        table.add_column("key", overflow="fold", min_width=key_width)
        table.add_column("type", overflow="fold")
        table.add_column("default", overflow="fold")
        table.add_column("description", overflow="fold", min_width=24)
        for row in rows:  # plain text: a description with [brackets] is not rich markup
            table.add_row(*(Text(cell) for cell in row))
    else:  # a narrow terminal: type and default go under the key, the description keeps its column
        table.add_column("key, type = default", overflow="fold", width=min(key_width, console.width // 2 - 2))
        table.add_column("description", overflow="fold")
        for key, type_, default, description in rows:
            below = f"{type_} = {default}" if default else type_
            table.add_row(Text(key) + Text("\n" + below, style="dim"), Text(description))
    console.print(table)


@tasks_app.command("validate")
def tasks_validate(
    files: Annotated[list[Path], typer.Argument(metavar="FILE", help="Task TOML files.")],
) -> None:
    """Validate task files; exit 2 if any has a problem, naming the file and dotted key of each."""
    cmd = _commands()

    bad = 0
    for path in files:
        try:
            cmd.load_task(path)
        except SpecError as exc:
            print_error(exc)
            bad += 1
        else:
            _console().print(f"[green]ok[/green] {path}")
    if bad:
        raise typer.Exit(2)


@app.command()
def train(
    task: Annotated[str | None, typer.Argument(metavar="TASK", help="Task name or TOML file (not needed with "
                                               "--resume).")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", metavar=_KV, help=_SET_HELP)] = None,
    seed: Annotated[int | None, typer.Option(metavar="N", show_default=_task("sim.seed"),
                                             help="Seed (sim.seed).")] = None,
    num_envs: Annotated[int | None, typer.Option("--num-envs", metavar="N", show_default=_task("sim.num_envs"),
                                                 help="Parallel envs (sim.num_envs).")] = None,
    iterations: Annotated[int | None, typer.Option(metavar="N", show_default=_task("train.iterations"),
                                                   help="PPO iterations (train.iterations).")] = None,
    llm: Annotated[str | None, typer.Option(metavar="LABELLER", show_default=_task("llm.labeller"),
                                            help=_LLM_HELP)] = None,
    device: Annotated[str | None, typer.Option(metavar="cpu|cuda", show_default=_task("train.device"),
                                               help="Where PPO and the predictor run (train.device).")] = None,
    run_dir: Annotated[Path | None, typer.Option("--run-dir", metavar="DIR", show_default=_task("train.run_dir"),
                                                 help="Root folder of runs (train.run_dir).")] = None,
    resume: Annotated[str | None, typer.Option(metavar="RUN", help="Continue a run: its folder, or "
                                               "'latest'.")] = None,
    init_from: Annotated[str | None, typer.Option("--init-from", metavar="RUN[:N]", help="Start the policy from "
                                                  "another run: RUN, RUN:CHECKPOINT or zoo:NAME "
                                                  "(train.init_from).")] = None,
    no_preference: Annotated[bool, typer.Option("--no-preference", help="PPO baseline: no labeller, no "
                                                "predictor (preference.enabled = false).")] = False,
    paper: Annotated[bool, typer.Option("--paper", help="The paper's method exactly (task.profile = "
                                        "\"paper\"; docs/fidelity.md); --set still wins.")] = False,
) -> None:
    """Train a policy: collect -> label -> fit -> PPO, with checkpoints you can --resume."""
    if resume is not None and init_from is not None:
        raise SpecError(None, "--init-from", "starts a new run and --resume continues one: give one of them")
    overrides, flags = _overrides(
        [("--paper", "task.profile", "paper" if paper else None)], set_,
        [("--seed", "sim.seed", seed), ("--num-envs", "sim.num_envs", num_envs),
         ("--iterations", "train.iterations", iterations), ("--llm", "llm.labeller", llm),
         ("--device", "train.device", device), ("--run-dir", "train.run_dir", run_dir),
         ("--init-from", "train.init_from", init_from),
         ("--no-preference", "preference.enabled", False if no_preference else None)])
    cmd = _commands()

    with _naming_flags(flags):
        code = cmd.run_training(task, overrides, resume, _console())
    raise typer.Exit(code)


@app.command()
def label(
    task: Annotated[str, typer.Argument(metavar="TASK", help="Task name or TOML file.")],
    segments: Annotated[Path | None, typer.Option(metavar="FILE", help="Saved segment pairs (lapp-pairs "
                                                  ".npz).")] = None,
    out: Annotated[Path | None, typer.Option(metavar="FILE", help="Where to write the labelled pairs.")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Show the first prompt, its tokens and the run's "
                                          "estimated cost; send nothing.")] = False,
    collect: Annotated[int | None, typer.Option(metavar="N", help="Roll out a random policy and save N "
                                                "unlabelled pairs to --out (for offline labelling).")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", metavar=_KV, help=_SET_HELP)] = None,
    llm: Annotated[str | None, typer.Option(metavar="LABELLER", show_default=_task("llm.labeller"),
                                            help=_LLM_HELP)] = None,
    paper: Annotated[bool, typer.Option("--paper", help="The paper's method (task.profile = \"paper\"): "
                                        "its adaptive-criteria prompts.")] = False,
) -> None:
    """Label segment pairs with the task's labeller (or --dry-run to read the prompts before paying).

    Exit codes: 0 labels written; 1 no pair got a usable label (nothing written, the reason on one line);
    2 bad input (task, pairs file, --out, cache, API key or model rejected); 3 budget cap hit with
    llm.on_budget = "stop" (what was labelled is written)."""
    cmd = _commands()

    overrides, flags = _overrides([("--paper", "task.profile", "paper" if paper else None)], set_,
                                  [("--llm", "llm.labeller", llm or None)])
    with _naming_flags(flags):
        spec = cmd.load_task(resolve_task(task), overrides)
    if segments is not None and not segments.is_file():
        raise SpecError(segments, "--segments", "file not found")
    console = _console()
    if dry_run:
        _pairs_file_errors(lambda: cmd.run_label_dry_run(spec, segments, console), segments)
        return
    if collect is not None:
        if out is None or collect < 1:
            raise SpecError(None, "--collect", "give a positive number of pairs and --out FILE")
        from rich.text import Text

        check_writable(out, "--out")  # before the rollout
        pairs = cmd.rollout_pairs(spec, collect)
        _write_or_fail(lambda: pairs.save(out), out, "the pairs")
        console.print(Text(f"saved {len(pairs)} unlabelled pairs to {out}"), soft_wrap=True)
        return
    if segments is None or out is None:
        raise SpecError(None, "--segments/--out", "give --segments FILE and --out FILE (or --dry-run, --collect N)")

    try:
        batch = _pairs_file_errors(lambda: cmd.run_label(spec, segments, out, console), segments)
    except cmd.LabellerError as exc:  # a missing or rejected key, an unknown model: fix a setting, no retry helps
        raise SpecError(spec.source_file, exc.key, str(exc)) from None
    except cmd.LabellingFailed as exc:
        error_line(str(exc))
        raise typer.Exit(1) from None
    if batch.budget_hit and spec.llm.on_budget == "stop":
        raise typer.Exit(3)


@app.command()
def fit(
    task: Annotated[str, typer.Option("--task", metavar="TASK", help="Task name or TOML file (its \\[preference] "
                                      "section).")],
    labels: Annotated[Path, typer.Option(metavar="FILE", help="Labelled pairs (.npz from lapp label or a run's "
                                         "dataset.npz).")],
    out: Annotated[Path | None, typer.Option(metavar="DIR", show_default="LABELS.predictor beside the labels file",
                                             help="Folder for the fitted predictor.")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", metavar=_KV, help=_SET_HELP)] = None,
    seed: Annotated[int | None, typer.Option(metavar="N", show_default=_task("sim.seed"),
                                             help="Seed of the member initialisations and the split.")] = None,
) -> None:
    """Fit the preference-predictor ensemble on a saved labelled dataset and print the member table."""
    cmd = _commands()

    spec = cmd.load_task(resolve_task(task), set_ or [])
    if not labels.is_file():
        raise SpecError(labels, "--labels", "file not found")

    _pairs_file_errors(lambda: cmd.run_fit(spec, labels, out, _console(), seed=seed), labels)


def _pairs_file_errors(call, path: Path | None):
    """Unreadable or mismatched pair files are input errors (exit 2), not tracebacks.  A SpecError already
    names its own file (the pairs file, --out, the cache): it passes through unchanged."""
    try:
        return call()
    except SpecError:
        raise
    except ValueError as exc:
        raise SpecError(path, None, " ".join(str(exc).split())) from None


def _write_or_fail(write, path: Path, what: str) -> None:
    """An output that fails after the early check (disk full, replaced by a file): one line, exit 2."""
    try:
        write()
    except OSError as exc:
        raise SpecError(path, "--out", f"cannot write {what} ({exc.strerror or type(exc).__name__})") from None


def _toml_value(value: object) -> str:
    import json

    if isinstance(value, bool):
        return "true" if value else "false"
    return json.dumps(str(value)) if isinstance(value, (str, Path)) else str(value)


Flag = tuple[str, str, Any]  # (the flag, the dotted key it sets, its value: None when not given)


def _overrides(first: list[Flag], set_: list[str] | None, then: list[Flag]) -> tuple[list[str], dict[str, str]]:
    """The ``KEY=VALUE`` overrides in the order they apply (``first`` flags, the ``--set`` items, ``then``
    flags: a later one wins) and, for each key a flag gave last, that flag."""
    overrides: list[str] = []
    last: dict[str, str | None] = {}

    def add(flags: list[Flag]) -> None:
        for flag, key, value in flags:
            if value is not None:
                overrides.append(f"{key}={_toml_value(value)}")
                last[key] = flag

    add(first)
    for item in set_ or []:
        overrides.append(item)
        last[item.split("=", 1)[0].strip()] = None
    add(then)
    return overrides, {key: flag for key, flag in last.items() if flag is not None}


@contextlib.contextmanager
def _naming_flags(flags: Mapping[str, str]) -> Iterator[None]:
    """An error about a key that a flag set names the flag the user typed (``--num-envs: sim.num_envs: ...``),
    not ``--set``, wherever it is found (loading the spec, checking --init-from or the run folder)."""
    try:
        yield
    except SpecError as exc:
        raise exc.naming_flags(flags) from None


_RUN_HELP = "Run directory (runs/<task>/<stamp>_<seed>), 'latest' or zoo:NAME (a pretrained policy)."
_CKPT_HELP = "Checkpoint: iterations completed (e.g. 50) or 'latest'."
_CMD_HELP = "Forward velocity command, m/s."
_CMD_DEFAULT = "1.5; 1.0 on stairs"


@app.command("eval")
def eval_(
    run: Annotated[str, typer.Argument(metavar="RUN", help=_RUN_HELP)],
    metric: Annotated[str, typer.Option(metavar="NAMES", help="sync_error, cadence, backflip_rotation, "
                                        "velocity_tracking, gait, "
                                        "success_rate, fall_rate or all; several as a,b.")] = "all",
    checkpoint: Annotated[str, typer.Option(metavar="N|latest", help=_CKPT_HELP)] = "latest",
    episodes: Annotated[int, typer.Option(metavar="N", help="Episodes (one per parallel env).")] = 10,
    command: Annotated[float | None, typer.Option(metavar="M/S", show_default=_CMD_DEFAULT,
                                                 help=_CMD_HELP)] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object and nothing else.")] = False,
    randomize: Annotated[bool, typer.Option("--randomize", help="Keep the task's domain randomisation.")] = False,
    set_: Annotated[list[str] | None, typer.Option("--set", metavar=_KV,
                                                   help="Override KEY=VALUE of the run's spec; repeatable.")] = None,
) -> None:
    """Evaluate a checkpoint: deterministic policy, fixed command, metrics with mean and spread over episodes."""
    cmd = _commands()

    raise typer.Exit(cmd.run_eval(run, metric, _console(), checkpoint=checkpoint, episodes=episodes, command=command,
                                  json_out=json_out, randomize=randomize, overrides=set_ or []))


@app.command()
def compare(
    runs: Annotated[list[str], typer.Argument(metavar="RUN", help="Run directories (or 'latest').")],
    metric: Annotated[str, typer.Option(metavar="NAMES", help="Eval metric(s), as for lapp eval.")] = "all",
    checkpoint: Annotated[str, typer.Option(metavar="N|latest", help=_CKPT_HELP)] = "latest",
    episodes: Annotated[int, typer.Option(metavar="N", help="Episodes per run.")] = 10,
    command: Annotated[float | None, typer.Option(metavar="M/S", show_default=_CMD_DEFAULT,
                                                 help=_CMD_HELP)] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object and nothing else.")] = False,
) -> None:
    """Evaluate several runs on the same metric: one row per run (a sweep summary)."""
    cmd = _commands()

    raise typer.Exit(cmd.run_compare(runs, metric, _console(), checkpoint=checkpoint, episodes=episodes,
                                     command=command, json_out=json_out))


@app.command()
def sweep(
    file: Annotated[Path, typer.Argument(metavar="FILE", help="Sweep file (TOML): tasks x settings x seeds, and "
                                         "the eval.")],
    dir_: Annotated[Path | None, typer.Option("--dir", metavar="DIR", show_default="sweeps/<name>",
                                              help="The sweep folder; a "
                                              "re-run continues it.")] = None,
    ray: Annotated[str | None, typer.Option(metavar="ADDRESS", help="Run the trials on Ray: a cluster address, "
                                            "or 'local'.")] = None,
    parallel: Annotated[int | None, typer.Option(min=1, metavar="N", show_default="the sweep file's sweep.parallel",
                                                 help="Trials at once, locally (sweep.parallel).")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="List the trials and their commands; run none.")] = False,
    set_: Annotated[list[str] | None, typer.Option("--set", metavar=_KV, help="Override a key of the sweep file, "
                                                   "KEY=VALUE "
                                                   "(TOML value), e.g. 'sweep.init_from=\"runs/plane/RUN\"'; "
                                                   "repeatable.")] = None,
    only: Annotated[str | None, typer.Option(metavar="NAMES", help="Only these trials, as a,b: settings, tasks, "
                                             "seeds (s0) or "
                                             "trial ids; the others wait for a later run.")] = None,
) -> None:
    """Train and evaluate every trial of a sweep: locally in a process pool or on a Ray cluster; resumable."""
    cmd = _commands()

    raise typer.Exit(cmd.run_sweep(file, _console(), folder=dir_, ray=ray, parallel=parallel, dry_run=dry_run,
                                   overrides=set_ or [], only=only))


@app.command()
def report(
    sweeps: Annotated[list[Path], typer.Argument(metavar="SWEEP", help="Sweep folders (what lapp sweep wrote).")],
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object and nothing else.")] = False,
    markdown_out: Annotated[bool, typer.Option("--markdown", help="Print the tables as Markdown and nothing "
                                               "else (for files; lapp's docs pages embed it).")] = False,
    out: Annotated[Path | None, typer.Option(metavar="DIR", help="Also write report.md (every table), "
                                             "report.json and curves.png here.")] = None,
    metric: Annotated[str | None, typer.Option(metavar="A,B", help="These eval metrics, or all (default: the sweep "
                                               "file's own metrics, speed error, foot slip, falls and its "
                                               "criterion's).")] = None,
    checkpoints: Annotated[bool, typer.Option("--checkpoints", help="Also a table per task x setting over its "
                                              "evaluated checkpoints.")] = False,
) -> None:
    """Tables over seeds (mean ± std per task x setting, time to criterion) and seed-band curves."""
    cmd = _commands()

    raise typer.Exit(cmd.run_report(sweeps, _console(), json_out=json_out, out=out, metric=metric,
                                    markdown_out=markdown_out, checkpoints=checkpoints))


@app.command()
def play(
    run: Annotated[str, typer.Argument(metavar="RUN", help=_RUN_HELP)],
    checkpoint: Annotated[str, typer.Option(metavar="N|latest", help=_CKPT_HELP)] = "latest",
    video: Annotated[Path | None, typer.Option(metavar="FILE", show_default="RUN/videos/<checkpoint>.mp4",
                                               help="Output .mp4 (or .gif).")] = None,
    frames: Annotated[Path | None, typer.Option(metavar="DIR", help="Write PNG frames into this folder "
                                                "instead.")] = None,
    seconds: Annotated[float, typer.Option(metavar="S", help="Length of the recording, s.")] = 10.0,
    command: Annotated[float | None, typer.Option(metavar="M/S", show_default=_CMD_DEFAULT,
                                                 help=_CMD_HELP)] = None,
    fps: Annotated[float, typer.Option(metavar="FPS", help="Frames per second (rounded to whole policy "
                                       "steps).")] = 25.0,
    width: Annotated[int, typer.Option(metavar="PX", help="Frame width, px.")] = 640,
    height: Annotated[int, typer.Option(metavar="PX", help="Frame height, px.")] = 480,
    set_: Annotated[list[str] | None, typer.Option("--set", metavar=_KV,
                                                   help="Override KEY=VALUE of the run's spec; repeatable.")] = None,
) -> None:
    """Render the policy offscreen (EGL or OSMesa, no display) with a camera following the robot."""
    cmd = _commands()

    raise typer.Exit(cmd.run_play(run, _console(), checkpoint=checkpoint, video=video, frames=frames, seconds=seconds,
                                  command=command, fps=fps, width=width, height=height, overrides=set_ or []))


@app.command()
def plot(
    run: Annotated[str, typer.Argument(metavar="RUN", help=_RUN_HELP)],
    out: Annotated[Path | None, typer.Option(metavar="DIR", show_default="RUN/plots",
                                             help="Folder for the PNGs.")] = None,
    checkpoint: Annotated[str, typer.Option(metavar="N|latest", help=_CKPT_HELP)] = "latest",
    command: Annotated[float | None, typer.Option(metavar="M/S", show_default=_CMD_DEFAULT,
                                                 help=_CMD_HELP)] = None,
    seconds: Annotated[float, typer.Option(metavar="S", help="Seconds of the episode in the gait diagram.")] = 5.0,
    set_: Annotated[list[str] | None, typer.Option("--set", metavar=_KV,
                                                   help="Override KEY=VALUE of the run's spec; repeatable.")] = None,
) -> None:
    """PNGs: gait diagram, base height and pitch over an episode, learning curves from TensorBoard."""
    cmd = _commands()

    raise typer.Exit(cmd.run_plot(run, _console(), out=out, checkpoint=checkpoint, command=command, seconds=seconds,
                                  overrides=set_ or []))


@app.command()
def export(
    run: Annotated[str, typer.Argument(metavar="RUN", help=_RUN_HELP)],
    format_: Annotated[str, typer.Option("--format", metavar="FORMAT", help="onnx or torchscript.")] = "onnx",
    out: Annotated[Path | None, typer.Option(metavar="FILE", show_default="RUN/export/policy_<N>.onnx or .pt",
                                             help="Model file.")] = None,
    checkpoint: Annotated[str, typer.Option(metavar="N|latest", help=_CKPT_HELP)] = "latest",
) -> None:
    """Export the actor (with observation normalisation, any batch size) and a JSON for deployment."""
    cmd = _commands()

    raise typer.Exit(cmd.run_export(run, format_, _console(), out=out, checkpoint=checkpoint))


@zoo_app.command("list")
def zoo_list() -> None:
    """List the zoo's policies: task, source, training budget, and whether the files match the card (the
    description and the claim CI checks: `lapp zoo show NAME`).

    Looked up in $LAPP_ZOO_DIR, ./zoo (local), then the shipped zoo: the first name found wins."""
    from rich.table import Table
    from rich.text import Text

    cmd = _commands()

    table = Table(caption="the card of one: lapp zoo show NAME")
    table.add_column("name", no_wrap=True)  # a name is what the user types next: never cut
    for column in ("task", "source", "trained", "files"):
        table.add_column(column, overflow="fold")
    for ref in cmd.find_entries().values():
        source = ref.source + "".join(f", shadows {hidden}" for hidden in ref.shadows)
        try:
            card = cmd.read_card(ref.path / "card.toml")
        except SpecError as exc:  # one bad entry is shown in its row; the others are still listed
            table.add_row(Text(ref.name), "?", Text(source), "", Text(f"cannot read: {exc}"))
            continue
        try:
            cmd.Entry(ref.name, ref.path, ref.source, card).verify()
            check = "match the card"
        except SpecError as exc:
            check = f"refused: {exc}"
        t = card.training
        clock = "" if t.wall_clock_s is None else f", {t.wall_clock_s / 60:.0f} min"
        trained = f"{t.iterations} it, {t.env_steps / 1e6:.2f} M env steps{clock}"
        table.add_row(Text(ref.name), Text(card.task), Text(source), Text(trained), Text(check))
    _console().print(table)


@zoo_app.command("show")
def zoo_show(
    name: Annotated[str, typer.Argument(metavar="NAME", help="Zoo entry name (plane-walk or zoo:plane-walk).")],
) -> None:
    """Print an entry's card, then check its files against the card's sha256 (exit 2 on a mismatch)."""
    cmd = _commands()

    entry = cmd.find_entry(name)
    console = _console()
    console.print(f"zoo:{entry.name}  ({entry.source}: {entry.path})", markup=False, soft_wrap=True)
    console.print(entry.card_file.read_text(encoding="utf-8"), markup=False, soft_wrap=True, end="")
    entry.verify()
    console.print(f"files: {len(entry.card.files)} match the card's sha256", markup=False)


@zoo_app.command("add")
def zoo_add(
    run: Annotated[str, typer.Argument(metavar="RUN", help="Run directory (or 'latest') to take the policy from.")],
    name: Annotated[str, typer.Option(metavar="NAME", help="Entry name, e.g. plane-walk (zoo:NAME).")],
    claim: Annotated[list[str], typer.Option(metavar="METRIC<=X|METRIC>=X", help="What the policy does, as a "
                                             "bound on an eval metric's mean (CI checks it); repeatable.")],
    checkpoint: Annotated[str, typer.Option(metavar="N|latest", help=_CKPT_HELP)] = "latest",
    description: Annotated[str | None, typer.Option(metavar="TEXT", show_default="the task's task.description",
                                                    help="One line for the card.")] = None,
    trained_with: Annotated[str | None, typer.Option("--trained-with", metavar="COMMAND",
                                                     show_default="lapp train spec.toml",
                                                     help="The command line that trained the run (the run does "
                                                     "not record it).")] = None,
    machine: Annotated[str | None, typer.Option(metavar="TEXT", show_default="this machine (OS, CPU, cores)",
                                                help="Where the run trained.")] = None,
    command: Annotated[float | None, typer.Option(metavar="M/S", show_default=_CMD_DEFAULT,
                                                 help="Forward velocity command of the evaluation and the claim, "
                                                 "m/s.")] = None,
    episodes: Annotated[int, typer.Option(metavar="N", help="Episodes of the card's evaluation.")] = 10,
    metric: Annotated[str, typer.Option(metavar="NAMES", help="Eval metric(s) of the card, as for lapp "
                                        "eval.")] = "all",
    claim_episodes: Annotated[int, typer.Option("--claim-episodes", metavar="N",
                                                help="Episodes of the short evaluation CI checks the claim "
                                                "on.")] = 2,
    zoo_dir: Annotated[Path, typer.Option("--zoo-dir", metavar="DIR", help="Zoo folder to write NAME/ into "
                                          "(./zoo is the shipped zoo in a source checkout).")] = Path("zoo"),
    force: Annotated[bool, typer.Option("--force", help="Replace an entry of that name.")] = False,
) -> None:
    """Make a zoo entry from a run checkpoint: weights-only policy, spec, evaluation and card (with sha256)."""
    cmd = _commands()

    console = _console()
    entry = cmd.add_entry(run, name, zoo_dir, claim, checkpoint=checkpoint, description=description,
                      trained_with=trained_with, machine=machine, command=command, episodes=episodes,
                      metric=metric, claim_episodes=claim_episodes, force=force,
                      say=lambda line: console.print(line, markup=False, soft_wrap=True, style="dim"))
    policy = entry.card.policy
    console.print(f"wrote zoo:{entry.name} to {entry.path} (policy {policy.bytes / 1024:.0f} KiB, sha256 "
                  f"{entry.card.files[policy.file][:16]}...); claim: {entry.card.claim.summary}",
                  markup=False, soft_wrap=True)


def print_error(exc: SpecError) -> None:
    """One plain-text line per problem on stderr."""
    for line in exc.lines():
        error_line(line)


def main() -> None:
    try:
        app()
    except SpecError as exc:
        print_error(exc)
        sys.exit(2)
