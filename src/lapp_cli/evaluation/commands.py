"""What ``lapp eval``, ``compare``, ``play``, ``plot`` and ``export`` do, with plain arguments.

Each function checks its input before anything heavy is imported (a bad metric name fails in a moment),
and output paths before any policy is loaded or frame rendered; raises ``SpecError`` for bad input (the
CLI exits 2) and returns the exit code otherwise.  Paths and messages are printed as plain text, never as
rich markup (a folder may be called ``r[red]``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lapp_cli.evaluation import metrics as eval_metrics
from lapp_cli.evaluation import plots
from lapp_cli.evaluation.episodes import run_episodes
from lapp_cli.evaluation.export import SUFFIX, export_policy
from lapp_cli.evaluation.policy import default_command, load_policy, run_spec
from lapp_cli.evaluation.render import RenderError, TrackingRenderer, open_sink, select_gl
from lapp_cli.io import check_writable
from lapp_cli.spec.errors import SpecError, error_line, note_line
from lapp_cli.state import schema_for
from lapp_cli.training.rundir import RunDir

if TYPE_CHECKING:
    from rich.console import Console

    from lapp_cli.spec.models import TaskSpec


def _positive(value: float, option: str) -> None:
    if not value > 0:
        raise SpecError(None, option, f"must be positive, not {value}")


def _command_used(spec: TaskSpec, command: float | None) -> float | None:
    if not spec.sim.commands.enabled:
        return None
    return default_command(spec) if command is None else float(command)


def _short(run: RunDir) -> str:
    if run.label != str(run.path):  # a zoo entry: its name, not the folder it was installed in
        return run.label
    return f"{run.path.parent.name}/{run.path.name}"


def _checkpoint(run: RunDir, which: str | int) -> int:
    """The checkpoint to load, chosen once (a training run may publish a newer one meanwhile) and as a
    resume chooses it: for ``latest`` the newest complete one, with one line on stderr when a damaged newer
    one was skipped or the ``latest`` pointer is off.  Returns its number, which names it from then on."""
    path, note = run.select_checkpoint(which)
    if note:
        note_line(f"{run.label}: {note}")
    return int(path.name)


# --- eval / compare -------------------------------------------------------------------------------


def evaluate(run: RunDir, spec: TaskSpec, names: Sequence[str], checkpoint: str | int, episodes: int,
             command: float | None, randomize: bool) -> dict[str, Any]:
    """Run the episodes and return the JSON object ``lapp eval --json`` prints."""
    with load_policy(run, checkpoint, num_envs=episodes, command=command, randomize=randomize, spec=spec) as lp:
        recorded = run_episodes(lp, eval_metrics.required_state(names, lp.spec))
        results = eval_metrics.summarize(names, recorded, lp.spec)
        iteration = lp.iteration
    rule = eval_metrics.success_rule(spec)
    out: dict[str, Any] = {
        "run": run.label, "checkpoint": iteration, "task": spec.task.name,
        "command": _command_used(spec, command), "episodes": episodes, "randomize": randomize,
        "metrics": results,
    }
    if "success_rate" in names and rule is not None:
        out["success"] = rule.description
    return out


def _prepare(run_arg: str | Path, metric: str | Sequence[str], checkpoint: str | int, episodes: int,
             overrides: Sequence[str]) -> tuple[RunDir, TaskSpec, list[str], int]:
    run = RunDir.find(run_arg)
    spec = run_spec(run, overrides)
    names = eval_metrics.resolve(metric, spec)
    if episodes < 1:
        raise SpecError(None, "--episodes", f"must be at least 1, not {episodes}")
    number = _checkpoint(run, checkpoint)  # fails now, with the checkpoints there are, before torch loads
    return run, spec, names, number


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def run_eval(run: str | Path, metric: str | Sequence[str], console: Console, checkpoint: str | int = "latest",
             episodes: int = 10, command: float | None = None, json_out: bool = False, randomize: bool = False,
             overrides: Sequence[str] = ()) -> int:
    rundir, spec, names, number = _prepare(run, metric, checkpoint, episodes, overrides)
    result = evaluate(rundir, spec, names, number, episodes, command, randomize)
    if json_out:
        console.file.write(json.dumps(result) + "\n")
        console.file.flush()
        return 0
    from rich.markup import escape
    from rich.table import Table

    cmd = "none (task has no command)" if result["command"] is None else f"{result['command']:g} m/s"
    console.print(f"[bold]{escape(result['task'])}[/bold]  run {escape(rundir.label)}  "
                  f"checkpoint {result['checkpoint']}  command {cmd}  {episodes} episodes  "
                  f"randomisation {'on' if randomize else 'off'}",
                  soft_wrap=True)
    table = Table()
    table.add_column("metric", no_wrap=True, min_width=max(len(k) for k in result["metrics"]))
    for name in ("mean", "std", "min", "max"):
        table.add_column(name, justify="right", no_wrap=True)
    table.add_column("unit")
    group = None
    for label, s in result["metrics"].items():
        if group is not None and s["group"] != group:
            table.add_section()
        group = s["group"]
        table.add_row(label, _fmt(s["mean"]), _fmt(s["std"]), _fmt(s["min"]), _fmt(s["max"]), s["unit"])
    console.print(table)
    if "success" in result:
        console.print(f"success means: {result['success']}", soft_wrap=True)
    return 0


def run_compare(runs: Sequence[str | Path], metric: str | Sequence[str], console: Console,
                checkpoint: str | int = "latest", episodes: int = 10, command: float | None = None,
                json_out: bool = False, randomize: bool = False) -> int:
    """One row per run: the same metric(s) on each (a sweep summary)."""
    if not runs:
        raise SpecError(None, "RUN", "give at least one run directory")
    prepared = [_prepare(r, metric, checkpoint, episodes, ()) for r in runs]  # every run checked first
    results = []
    for rundir, spec, names, number in prepared:
        if not json_out:
            console.print(f"evaluating {rundir.path} ...", style="dim", markup=False)
        results.append(evaluate(rundir, spec, names, number, episodes, command, randomize))
    if json_out:
        console.file.write(json.dumps({"metric": metric if isinstance(metric, str) else ",".join(metric),
                                       "runs": results}) + "\n")
        console.file.flush()
        return 0
    from rich.table import Table
    from rich.text import Text

    labels: list[str] = []
    for r in results:
        labels += [k for k in r["metrics"] if k not in labels]
    table = Table()
    table.add_column("run", no_wrap=True, min_width=max(len(_short(r)) for r, *_ in prepared))
    for name in ("task", "checkpoint", "command", *labels):
        table.add_column(name, no_wrap=True)
    for (rundir, *_), r in zip(prepared, results, strict=True):
        cells = []
        for label in labels:
            s = r["metrics"].get(label)
            cells.append("-" if s is None else f"{_fmt(s['mean'])} ± {_fmt(s['std'])}")
        table.add_row(Text(_short(rundir)), Text(r["task"]), str(r["checkpoint"]),
                      "-" if r["command"] is None else f"{r['command']:g}", *cells)
    console.print(table)
    console.print(f"mean ± std over {episodes} episodes per run", style="dim")
    return 0


# --- play -----------------------------------------------------------------------------------------


def run_play(run: str | Path, console: Console, checkpoint: str | int = "latest", video: Path | None = None,
             frames: Path | None = None, seconds: float = 10.0, command: float | None = None, fps: float = 25.0,
             width: int = 640, height: int = 480, overrides: Sequence[str] = ()) -> int:
    """Render the deterministic policy on one env, with a camera following the robot."""
    if video is not None and frames is not None:
        raise SpecError(None, "--video/--frames", "give one of --video and --frames, not both")
    _positive(seconds, "--seconds")
    _positive(fps, "--fps")
    if not (16 <= width <= 4096 and 16 <= height <= 4096):
        raise SpecError(None, "--width/--height", f"frame size {width}x{height} is outside 16..4096")
    rundir = RunDir.find(run)
    spec = run_spec(rundir, overrides)
    checkpoint = _checkpoint(rundir, checkpoint)
    if video is None and frames is None:
        video = rundir.outputs / "videos" / f"{checkpoint:06d}.mp4"
    if frames is not None:  # before loading the policy and rendering: not after a minute of frames
        check_writable(frames, "--frames", directory=True)
    else:
        check_writable(video, "--video")  # type: ignore[arg-type]
    try:
        gl = select_gl()  # before MuJoCo is imported
    except RenderError as exc:
        error_line(str(exc))
        return 1

    import torch

    with load_policy(rundir, checkpoint, num_envs=1, command=command, spec=spec) as lp:
        dt = lp.env.dt
        every = max(1, round(1.0 / (fps * dt)))
        rate = 1.0 / (every * dt)
        falls = 0
        try:
            camera = TrackingRenderer(lp.env.backend, width=width, height=height)
        except RenderError as exc:
            error_line(str(exc))
            return 1
        with camera:
            sink, note = open_sink(video, frames, rate)
            if note:
                console.print(f"note: {note}", soft_wrap=True, markup=False)
            try:
                obs = lp.vecenv.get_observations()
                sink.add(camera.frame())
                with torch.inference_mode():
                    for step in range(1, max(1, round(seconds / dt)) + 1):
                        obs, _, dones, extras = lp.vecenv.step(lp.policy(obs))
                        falls += int((dones & ~extras["time_outs"])[0])
                        if step % every == 0:
                            sink.add(camera.frame())
            finally:
                sink.close()
        iteration = lp.iteration
    console.print(f"wrote {sink.count} frames ({sink.count / rate:.1f} s at {rate:g} fps, OpenGL {gl}) of "
                  f"{spec.task.name} checkpoint {iteration} to {sink.path}"
                  + (f"; the robot fell {falls} time(s)" if falls else ""), soft_wrap=True, markup=False)
    return 0


# --- plot -----------------------------------------------------------------------------------------


def _target_height(spec: TaskSpec) -> float | None:
    for name, term in spec.reward.items():
        if name.startswith("base_height") and "target" in term.params:
            return float(term.params["target"])
    return None


def run_plot(run: str | Path, console: Console, out: Path | None = None, checkpoint: str | int = "latest",
             command: float | None = None, seconds: float = 5.0, overrides: Sequence[str] = ()) -> int:
    """Gait diagram and base motion of one deterministic episode, and the run's learning curves."""
    _positive(seconds, "--seconds")
    rundir = RunDir.find(run)
    spec = run_spec(rundir, overrides)
    has_checkpoint = bool(rundir.checkpoint_folders())
    if has_checkpoint or str(checkpoint) != "latest":
        checkpoint = _checkpoint(rundir, checkpoint)  # damaged ones are named here, not reported as "none yet"
    out = rundir.outputs / "plots" if out is None else out
    check_writable(out, "--out", directory=True)
    out.mkdir(parents=True, exist_ok=True)

    written: list[Path] = []
    scalars = plots.read_scalars(rundir.events) if rundir.events.is_dir() else {}
    if scalars:
        missing = "not logged in this run" if spec.preference.enabled else "PPO baseline: no preference"
        written.append(plots.learning_curves(scalars, out / "learning_curves.png",
                                             f"{spec.task.name} — {_short(rundir)}", missing))
    else:
        console.print("[yellow]note[/yellow]: no TensorBoard scalars in this run yet; no learning curves")
    family = schema_for(spec.sim.robot)
    if has_checkpoint and not set(eval_metrics.PLOT_STATE) <= set(family):
        console.print(f"note: the {family.name} family has no feet and base to draw; no gait or base plots")
    elif has_checkpoint:
        with load_policy(rundir, checkpoint, num_envs=1, command=command, spec=spec) as lp:
            episode = run_episodes(lp, eval_metrics.PLOT_STATE)
            dt, iteration = lp.env.dt, lp.iteration
        data = episode.data[0]
        cmd = _command_used(spec, command)
        title = f"{spec.task.name} @ {iteration}" + ("" if cmd is None else f", command {cmd:g} m/s")
        window = max(1, min(len(data["feet_contacts"]), round(seconds / dt)))
        written.append(plots.gait_diagram(data["feet_contacts"][:window], dt, out / "gait.png", title))
        written.append(plots.base_motion(data["base_height"], data["projected_gravity"], dt, out / "base.png",
                                         title, _target_height(spec)))
        if episode.terminated[0]:
            console.print(f"note: the episode ended in a fall after {episode.lengths_s[0]:.2f} s")
    else:
        console.print("[yellow]note[/yellow]: the run has no checkpoint yet; no gait or base plots")
    for path in written:
        console.print(f"wrote {path}", markup=False, soft_wrap=True)
    return 0


# --- export ---------------------------------------------------------------------------------------


def run_export(run: str | Path, fmt: str, console: Console, out: Path | None = None,
               checkpoint: str | int = "latest") -> int:
    """The actor with its observation normalisation as one ONNX or TorchScript file, and a JSON beside it."""
    if fmt not in SUFFIX:
        raise SpecError(None, "--format", f"unknown format {fmt!r}; choose onnx or torchscript")
    rundir = RunDir.find(run)
    spec = run_spec(rundir)
    checkpoint = _checkpoint(rundir, checkpoint)
    out = rundir.outputs / "export" / f"policy_{checkpoint:06d}{SUFFIX[fmt]}" if out is None else out
    if out.suffix == ".json":
        raise SpecError(None, "--out", "the model file cannot end in .json (the description goes there)")
    check_writable(out, "--out")

    with load_policy(rundir, checkpoint, num_envs=1, spec=spec) as lp:
        model, meta = export_policy(lp, fmt, out)  # type: ignore[arg-type]
    console.print(f"wrote {model} ({model.stat().st_size / 1024:.0f} KiB) and {meta}", markup=False, soft_wrap=True)
    return 0
