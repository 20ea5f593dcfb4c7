"""Running a sweep's trials: each is `lapp train` (or `--resume`) and then `lapp eval` on its checkpoints, as
subprocesses with the trial's thread budget, so trials never share a process or oversubscribe the cores.

One scheduling loop serves both executors: it keeps at most ``slots`` trials in flight and gives each its
share of the sweep's LLM budget when it starts (``cost_share``).  Locally a thread pool runs ``run_trial``;
on Ray each trial is a task asking for ``threads`` CPUs, and the folder must be on a filesystem every node
sees.  A re-run skips evaluated trials, evaluates trained ones and resumes stopped or killed ones from their
checkpoints.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any, NamedTuple

from lapp_cli.evaluation.metrics import rows
from lapp_cli.spec.errors import SpecError
from lapp_cli.sweep.spec import SweepSpec
from lapp_cli.sweep.trials import SweepDir, Trial
from lapp_cli.training.rundir import RunDir, read_meta

INTERRUPTED = 130
_RUNNING: set[subprocess.Popen[str]] = set()  # this process's trial subprocesses (local runs)
_RUNNING_LOCK = threading.Lock()
_STOP = threading.Event()  # set by a SIGTERM to the sweep: running trials checkpoint, no more start


class Stopped(Exception):
    """A trial's evaluation was cut short by a stop of the sweep; it is evaluated on the next run."""


def _run(cmd: list[str], env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    """``subprocess.run`` that a stop of the sweep can reach: the child is known until it ends."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    with _RUNNING_LOCK:
        _RUNNING.add(proc)
    try:
        if _STOP.is_set():  # the stop came while this child was starting
            proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate()
    finally:
        with _RUNNING_LOCK:
            _RUNNING.discard(proc)
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def _stop_trials(signum: int, frame: Any) -> None:
    """SIGTERM to ``lapp sweep`` (``kill PID``): pass it on to the running trials, which write a checkpoint
    and exit as stopped (a trial's SIGINT is ignored when the sweep was started in the background)."""
    _STOP.set()
    with _RUNNING_LOCK:
        for proc in _RUNNING:
            proc.send_signal(signal.SIGTERM)


def lapp_command() -> list[str]:
    """The `lapp` of this interpreter (a Ray worker may have another PATH)."""
    exe = shutil.which("lapp", path=str(Path(sys.executable).parent))
    return [exe or "lapp"]


def thread_overrides(threads: int) -> list[str]:
    return [f"sim.solver.nthread={threads}", f"train.torch_threads={threads}"]


def thread_env(threads: int) -> dict[str, str]:
    """The trial's environment: BLAS and OpenMP pools sized to its budget too."""
    env = dict(os.environ)
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        env[name] = str(threads)
    return env


def _sets(items: list[str]) -> list[str]:
    return [arg for item in items for arg in ("--set", item)]


def train_command(trial: Trial, spec: SweepSpec, run_root: Path, cost_cap: float | None) -> list[str]:
    """`lapp train` of a trial: a resume when its run folder exists, a new run otherwise."""
    last = thread_overrides(spec.sweep.threads) + ([f"llm.max_cost_usd={cost_cap!r}"] if cost_cap is not None else [])
    iterations = ["--iterations", str(spec.sweep.iterations)] if spec.sweep.iterations else []
    if trial.run is not None:
        return [*lapp_command(), "train", "--resume", trial.run, *iterations, *_sets(last)]
    init = ["--init-from", spec.sweep.init_from] if spec.sweep.init_from else []
    return [*lapp_command(), "train", trial.task, "--seed", str(trial.seed), "--run-dir", str(run_root),
            *iterations, *init, *_sets([*trial.overrides, *last])]


def _newest_run(run_root: Path) -> str | None:
    runs = sorted(run_root.glob("*/*/spec.toml"), key=lambda p: p.stat().st_mtime)
    return str(runs[-1].parent) if runs else None


class Point(NamedTuple):
    """What a complete checkpoint's metadata says about how far its run had come."""

    iteration: int
    saved: float  # epoch seconds
    env_steps: int
    cost: float | None  # USD paid for labels (None: unknown)
    labels: int  # usable labels gathered


def checkpoint_points(run: Path) -> list[Point]:
    """The run's complete checkpoints, in order."""
    rundir = RunDir(run)
    return [_point(read_meta(folder)) for folder in rundir.checkpoint_folders()
            if rundir.incomplete_reason(folder) is None]


def _point(meta: dict[str, Any]) -> Point:
    cost, labels = meta.get("cost_usd"), meta.get("labels_usable")
    return Point(int(meta["iteration"]), datetime.fromisoformat(str(meta.get("saved_at"))).timestamp(),
                 int(meta.get("env_steps", 0)), float(cost) if isinstance(cost, (int, float)) else None,
                 int(labels) if isinstance(labels, int) else 0)


def extend(spec: SweepSpec, sweep: SweepDir, trials: list[Trial]) -> list[Trial]:
    """Trials trained (and maybe evaluated) to fewer iterations than the sweep now asks for: set to go on
    training from their newest checkpoint, after which their new checkpoints are evaluated."""
    goal, longer = spec.sweep.iterations, []
    for trial in trials:
        if goal is None or trial.state not in ("trained", "evaluated") or trial.run is None:
            continue
        points = checkpoint_points(Path(trial.run)) if Path(trial.run).is_dir() else []
        if points and points[-1].iteration < goal:
            trial.state = "stopped"
            sweep.save(trial)
            longer.append(trial)
    return longer


def spent(trial: Trial) -> float:
    """USD the trial's run has paid for labels so far (its newest complete checkpoint's count)."""
    if trial.run is None or not Path(trial.run).is_dir():
        return 0.0
    newest = RunDir(trial.run).latest_checkpoint()
    return (_point(read_meta(newest)).cost or 0.0) if newest is not None else 0.0


def _wanted(spec: SweepSpec, run: Path) -> list[Point]:
    ev = spec.eval
    points = checkpoint_points(run)
    return (points if ev.checkpoints == "all" else points[-1:] if ev.checkpoints == "latest"
            else [p for p in points if p.iteration in set(ev.checkpoints)])


def missing_metrics(spec: SweepSpec, row: dict[str, Any] | None) -> list[str]:
    """The sweep's eval metrics an evaluated checkpoint's row lacks (all of them when it has no row), so a
    metric added to the sweep file later is evaluated on its own, without training or re-evaluating the rest."""
    if row is None:
        return list(spec.eval.metrics)
    if "all" in spec.eval.metrics:  # which rows `all` gives depends on the task: an evaluated row has them
        return []
    return [name for name in spec.eval.metrics if any(r.label not in row["metrics"] for r in rows(name))]


def needs_evaluation(spec: SweepSpec, sweep: SweepDir, trials: list[Trial]) -> list[Trial]:
    """Evaluated trials whose chosen checkpoints lack one of the sweep's eval metrics: set to evaluate those."""
    reopened = []
    for trial in trials:
        if trial.state != "evaluated" or trial.run is None or not spec.eval.metrics or not Path(trial.run).is_dir():
            continue
        rows = {r["iteration"]: r for r in sweep.load_eval(trial.id)}
        if any(missing_metrics(spec, rows.get(p.iteration)) for p in _wanted(spec, Path(trial.run))):
            trial.state = "trained"
            sweep.save(trial)
            reopened.append(trial)
    return reopened


def _evaluate(trial: Trial, spec: SweepSpec, sweep: SweepDir) -> None:
    """Evaluate the chosen checkpoints on the metrics they lack; each result is saved as soon as it is in."""
    ev = spec.eval
    if not ev.metrics or trial.run is None:
        return
    rows = {r["iteration"]: r for r in sweep.load_eval(trial.id)}
    for iteration, saved, env_steps, _, labels in _wanted(spec, Path(trial.run)):
        names = missing_metrics(spec, rows.get(iteration))
        if not names:
            continue
        cmd = [*lapp_command(), "eval", trial.run, "--checkpoint", str(iteration), "--metric", ",".join(names),
               "--episodes", str(ev.episodes), "--json", *(["--command", repr(ev.command)] if ev.command is not None
                                                            else [])]
        out = _run(cmd, thread_env(spec.sweep.threads))
        if out.returncode != 0 and _STOP.is_set():
            raise Stopped
        if out.returncode != 0:
            raise RuntimeError(f"lapp eval of checkpoint {iteration} failed: {out.stderr.strip()[-300:]}")
        metrics = {name: {k: s[k] for k in ("mean", "std")} for name, s in json.loads(out.stdout)["metrics"].items()}
        row = rows.setdefault(iteration, {"iteration": iteration, "env_steps": env_steps, "labels": labels,
                                          "minutes": trial.active_seconds(saved) / 60.0, "metrics": {}})
        row["metrics"].update(metrics)
        sweep.save_eval(trial.id, list(rows.values()))


def close_killed_session(trial: Trial) -> None:
    """End a training session that a killed sweep left open at its run's newest checkpoint (the start when it
    saved none): what came after that was lost, and the time until the next session is not training time."""
    if not trial.sessions or trial.sessions[-1][1] is not None:
        return
    start = float(trial.sessions[-1][0])  # type: ignore[arg-type]
    points = checkpoint_points(Path(trial.run)) if trial.run is not None and Path(trial.run).is_dir() else []
    trial.sessions[-1][1] = max([start, *(p.saved for p in points)])


def run_trial(sweep_path: str, trial_id: str, spec_json: str, cost_cap: float | None) -> dict[str, Any]:
    """Train (or resume) then evaluate one trial; returns its final state.  Runs in a pool thread or a Ray
    worker, so it takes plain arguments and keeps everything it learns in the trial's folder."""
    spec = SweepSpec.model_validate_json(spec_json)
    sweep = SweepDir(sweep_path)
    trial = sweep.load(trial_id)
    env = thread_env(spec.sweep.threads)
    try:
        if trial.state in ("pending", "training", "stopped", "failed"):
            run_root = sweep.trial_dir(trial.id) / "runs"
            trial.run = trial.run or _newest_run(run_root)  # a trial killed before it saved its folder's name
            close_killed_session(trial)
            trial.state, trial.error = "training", None
            trial.sessions.append([time.time(), None])
            sweep.save(trial)
            proc = _run(train_command(trial, spec, run_root, cost_cap), env)
            trial.sessions[-1][1] = time.time()
            trial.run = trial.run or _newest_run(run_root)
            if proc.returncode == INTERRUPTED:
                trial.state = "stopped"
            elif proc.returncode != 0:
                trial.state = "failed"
                trial.error = (proc.stderr.strip() or proc.stdout.strip())[-500:]
            else:
                trial.state = "trained"
            sweep.save(trial)
        if trial.state == "trained":
            _evaluate(trial, spec, sweep)
            trial.state = "evaluated"
            sweep.save(trial)
    except Stopped:  # trained, partly evaluated: the next run evaluates the rest
        return {"id": trial.id, "state": "stopped", "error": None}
    except (RuntimeError, OSError, ValueError, KeyError, TypeError, SpecError) as exc:
        trial.state, trial.error = "failed", str(exc)[-500:]
        sweep.save(trial)
    return {"id": trial.id, "state": trial.state, "error": trial.error}


def cost_share(total: float, committed: float, waiting: int) -> float:
    """The LLM budget a starting trial may spend over its life, so the sweep's sum never exceeds ``total``:
    what is left after the ``committed`` dollars (running trials' caps, every other trial's spending so far)
    split evenly over the ``waiting`` trials still to start, the starting one among them."""
    return max(0.0, total - committed) / max(1, waiting)


def schedule(spec: SweepSpec, sweep: SweepDir, trials: list[Trial], slots: int,
             submit: Callable[[Trial, float | None], Any], wait: Callable[[list[Any]], tuple[Any, Any]],
             report: Callable[[dict[str, Any]], None]) -> list[dict[str, Any]]:
    """Start trials in order, at most ``slots`` at a time; ``submit`` starts one and returns a handle,
    ``wait`` blocks until one handle is done and returns (that handle, its result).  A trial that was
    stopped (Ctrl-C) stops the sweep from starting more."""
    todo = [t for t in trials if t.state != "evaluated"]
    results = [{"id": t.id, "state": t.state, "error": t.error} for t in trials if t.state == "evaluated"]
    in_flight: dict[Any, tuple[Trial, float | None]] = {}
    stopping = False
    while todo or in_flight:
        stopping = stopping or _STOP.is_set()
        while todo and len(in_flight) < slots and not stopping:
            trial = todo.pop(0)
            cap = None
            if spec.sweep.max_cost_usd is not None:
                running = {t.id: c or 0.0 for t, c in in_flight.values()}
                others = sum(spent(sweep.load(t.id)) for t in trials if t.id not in running and t.id != trial.id)
                cap = cost_share(spec.sweep.max_cost_usd, sum(running.values()) + others, 1 + len(todo))
            in_flight[submit(trial, cap)] = (trial, cap)
        if not in_flight:
            break
        handle, result = wait(list(in_flight))
        in_flight.pop(handle)
        results.append(result)
        report(result)
        stopping = stopping or result["state"] == "stopped"
    return results


def run_local(spec: SweepSpec, sweep: SweepDir, trials: list[Trial], report: Callable[[dict], None]
              ) -> list[dict[str, Any]]:
    spec_json = spec.model_dump_json()
    _STOP.clear()
    try:
        previous = signal.signal(signal.SIGTERM, _stop_trials)
    except ValueError:  # not the main thread: no signal to pass on
        previous = None
    try:
        return _run_pool(spec, sweep, trials, report, spec_json)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _run_pool(spec: SweepSpec, sweep: SweepDir, trials: list[Trial], report: Callable[[dict], None],
              spec_json: str) -> list[dict[str, Any]]:
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor
    from concurrent.futures import wait as wait_futures

    with ThreadPoolExecutor(max_workers=spec.parallel) as pool:
        def submit(trial: Trial, cap: float | None) -> Any:
            return pool.submit(run_trial, str(sweep.path), trial.id, spec_json, cap)

        def wait(handles: list[Any]) -> tuple[Any, Any]:
            done, _ = wait_futures(handles, return_when=FIRST_COMPLETED)
            handle = next(iter(done))
            return handle, handle.result()

        return schedule(spec, sweep, trials, spec.parallel, submit, wait, report)


def run_ray(spec: SweepSpec, sweep: SweepDir, trials: list[Trial], address: str,
            report: Callable[[dict], None]) -> list[dict[str, Any]]:
    """The same trials as Ray tasks of ``threads`` CPUs each; as many in flight as the cluster has room for."""
    try:
        import ray
    except ImportError:
        raise SpecError(None, "--ray", "Ray is not installed: pip install 'lapp-cli[ray]'") from None
    ray.init(address=None if address == "local" else address, include_dashboard=False,
             log_to_driver=False, configure_logging=False)
    try:
        remote = ray.remote(num_cpus=spec.sweep.threads)(run_trial)
        cpus = int(ray.cluster_resources().get("CPU", spec.sweep.threads))
        slots = max(1, cpus // spec.sweep.threads)
        spec_json = spec.model_dump_json()

        def submit(trial: Trial, cap: float | None) -> Any:
            return remote.remote(str(sweep.path.resolve()), trial.id, spec_json, cap)

        def wait(handles: list[Any]) -> tuple[Any, Any]:
            (ready,), _ = ray.wait(handles, num_returns=1)
            return ready, ray.get(ready)

        return schedule(spec, sweep, trials, slots, submit, wait, report)
    finally:
        ray.shutdown()
