"""``lapp zoo add``: a zoo entry made from a run checkpoint, card and evaluation included.

Everything on the card comes from the run (its resolved spec, the checkpoint's meta.json, the TensorBoard
events for the wall clock) or from evaluating the written policy file, except what the run does not record:
the command line and the machine it trained on (flags, with defaults said on the card).  The entry is built
in a hidden folder beside its final place and renamed into place once its card checks out.
"""

from __future__ import annotations

import json
import os
import platform
import re
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from lapp_cli import __version__
from lapp_cli.evaluation import metrics as eval_metrics
from lapp_cli.evaluation.commands import _command_used, evaluate
from lapp_cli.io import atomic_write, check_writable, load_tensors
from lapp_cli.spec.errors import SpecError, note_line
from lapp_cli.spec.models import Bound
from lapp_cli.training.rundir import RunDir, read_meta
from lapp_cli.validate import load_task
from lapp_cli.zoo import PREFIX
from lapp_cli.zoo import entries as zoo
from lapp_cli.zoo.entries import CARD, Card, Entry, read_card

_CLAIM = re.compile(r"\s*([A-Za-z0-9_.:-]+)\s*(<=|>=)\s*([^\s]+)\s*")
POLICY_CONTENTS = ("actor_state_dict and critic_state_dict (each with its observation normaliser when "
                   "ppo.empirical_normalization) and iter; no optimizer; torch.load(weights_only=True)")
DEFAULT_TRAINED_WITH = "lapp train spec.toml"


def parse_claims(items: Sequence[str]) -> dict[str, Bound]:
    """``METRIC<=X`` / ``METRIC>=X`` items as bounds (two items on one metric make one bound)."""
    if not items:
        raise SpecError(None, "--claim", "give at least one claim the policy meets, e.g. "
                        "--claim 'velocity_error<=0.1' --claim 'fall_rate<=0'")
    limits: dict[str, dict[str, float]] = {}
    for item in items:
        match = _CLAIM.fullmatch(item)
        try:
            value = float(match.group(3)) if match else None
        except ValueError:
            value = None
        if match is None or value is None:
            raise SpecError(None, "--claim", f"expected METRIC<=NUMBER or METRIC>=NUMBER, not {item[:60]!r}")
        limits.setdefault(match.group(1), {})["max" if match.group(2) == "<=" else "min"] = value
    return {label: Bound(**bound) for label, bound in limits.items()}


def describe_machine(device: str) -> str:
    """This machine in words: OS, CPU model, cores, and the torch device the spec trains on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace").splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.system()} {platform.machine()}, {cpu}, {os.cpu_count()} CPU cores; torch on {device}"


def wall_clock_s(events: Path, iterations: int) -> float | None:
    """Seconds the run took to its first ``iterations``: per TensorBoard file (one per start of the run), from
    its first event to its last event of an iteration below ``iterations``, summed; None without events."""
    if not events.is_dir():
        return None
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    total, found = 0.0, False
    for file in sorted(events.glob("events.out.tfevents.*")):
        try:
            acc = EventAccumulator(str(file), size_guidance={"scalars": 0})
            acc.Reload()
            start = acc.FirstEventTimestamp()
            ends = [e.wall_time for tag in acc.Tags().get("scalars", []) for e in acc.Scalars(tag)
                    if e.step < iterations]
        except Exception:  # a damaged events file times nothing; the card then says the clock is unknown
            continue
        if ends:
            total, found = total + max(ends) - start, True
    return round(total, 1) if found else None


def _toml_scalar(value: Any) -> str:
    import tomli_w

    if isinstance(value, list):  # one line (tomli_w writes one item a line)
        return "[" + ", ".join(_toml_scalar(v) for v in value) + "]"
    return tomli_w.dumps({"v": value}).split("=", 1)[1].strip()


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _inline(table: dict[str, Any]) -> str:
    return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_scalar(v)}" for k, v in table.items() if v is not None) + " }"


def dumps_card(card: dict[str, Any], header: str) -> str:
    """The card as TOML: top-level tables as ``[sections]``, a table of tables as a section of inline rows
    (one line per metric or bound), None left out; ``header`` as comment lines on top."""
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]

    def section(name: str, table: dict[str, Any]) -> None:
        lines.extend(["", f"[{name}]"])
        nested = {k: v for k, v in table.items() if isinstance(v, dict) and any(isinstance(x, dict)
                                                                                  for x in v.values())}
        for key, value in table.items():
            if value is None or key in nested:
                continue
            lines.append(f"{_toml_key(key)} = {_inline(value) if isinstance(value, dict) else _toml_scalar(value)}")
        for key, value in nested.items():
            section(f"{name}.{_toml_key(key)}", value)

    lines.append("")
    for key, value in card.items():
        if not isinstance(value, dict) and value is not None:
            lines.append(f"{_toml_key(key)} = {_toml_scalar(value)}")
    for key, value in card.items():
        if isinstance(value, dict):
            section(_toml_key(key), value)
    return "\n".join(lines) + "\n"


def _unit(result: dict[str, Any], label: str) -> str:
    unit = result["metrics"].get(label, {}).get("unit", "")
    return f" ({unit})" if " " in unit else f" {unit}" if unit else ""


def _round(x: float) -> float:
    return float(f"{x:.4g}")


def _eval_command(name: str, metric: str, episodes: int, command: float | None) -> str:
    cmd = "" if command is None else f" --command {command:g}"
    return f"lapp eval {PREFIX}{name}{cmd} --episodes {episodes} --metric {metric} --json"


def add_entry(run_arg: str, name: str, zoo_dir: Path, claims: Sequence[str], *, checkpoint: str = "latest",
              description: str | None = None, trained_with: str | None = None, machine: str | None = None,
              command: float | None = None, episodes: int = 10, metric: str = "all", claim_episodes: int = 2,
              force: bool = False, say: Callable[[str], None] = print) -> Entry:
    """Write ``zoo_dir/name`` from ``run_arg``'s ``checkpoint`` and return the entry (files checked)."""
    if not zoo.NAME.fullmatch(name):
        raise SpecError(None, "--name", f"{name[:70]!r}: expected lower-case letters, digits, '-' and '_' "
                        "(at most 64), starting with a letter or digit")
    bounds = parse_claims(claims)
    for flag, value in (("--episodes", episodes), ("--claim-episodes", claim_episodes)):
        if value < 1:
            raise SpecError(None, flag, f"must be at least 1, not {value}")
    run = RunDir.find(run_arg)
    if isinstance(run, zoo.ZooRun):
        raise SpecError(None, "RUN", f"{run.label} is already a zoo entry; give the run it was made from")
    source, note = run.select_checkpoint(checkpoint)
    if note:
        note_line(f"{run.label}: {note}")
    spec = load_task(run.spec_file, from_run=True)
    if spec.task.plugins:  # Python files outside the entry: it would not load anywhere else, and runs no code
        raise SpecError(run.spec_file, "task.plugins", "a zoo entry is data only: a run whose task imports "
                        f"Python plug-ins ({', '.join(Path(p).name for p in spec.task.plugins)}) cannot be one")
    names = eval_metrics.resolve(metric, spec)
    metric_arg = ",".join(names)
    dest = zoo_dir / name
    if dest.exists() and not force:
        raise SpecError(dest, "--name", "exists already; give --force to replace it")
    check_writable(zoo_dir, "--zoo-dir", directory=True)
    meta = read_meta(source)
    iteration = int(meta["iteration"])

    saved = load_tensors(source / "policy.pt", "policy checkpoint")
    shapes = zoo.check_policy_fits(saved, source / "policy.pt", spec, run.spec_file)
    zoo_dir.mkdir(parents=True, exist_ok=True)
    tmp = zoo_dir / f".tmp-{name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        policy_rel = _write_run_part(tmp, run, spec, source, saved, meta)
        staged = RunDir(tmp)  # the written files, read as a run: what users will load is what is evaluated
        used = _command_used(spec, command)
        say(f"evaluating the entry's weights-only copy of {run.label} checkpoint {iteration}: {episodes} "
            "episodes ...")
        result = evaluate(staged, spec, names, iteration, episodes, command, False)
        result["run"] = f"{PREFIX}{name}"
        say(f"checking the claim on {claim_episodes} episodes ...")
        short = evaluate(staged, spec, names, iteration, claim_episodes, command, False)
        summary = (f"{'' if used is None else f'at {used:g} m/s, '}{claim_episodes} episodes: "
                   + ", ".join(f"{label} {zoo.bound_text(b)}{_unit(result, label)}" for label, b in bounds.items()))
        claim = zoo.Claim(summary=summary, metric=metric_arg, episodes=claim_episodes, command_m_s=used, bounds=bounds)
        failed = [f"{n} episode{'s' if n != 1 else ''}: {why}" for n, r in ((episodes, result), (claim_episodes, short))
                  for why in zoo.claim_failures(claim, r)]
        if failed:
            raise SpecError(None, "--claim", "the evaluation does not bear the claim out: " + "; ".join(failed))
        (tmp / "eval.json").write_text(json.dumps(result) + "\n", encoding="utf-8")
        card = {
            "name": name, "description": description or spec.task.description, "task": spec.task.name,
            "robot": spec.sim.robot, "spec": "spec.toml", "lapp_version": __version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "training": {
                "command": trained_with or DEFAULT_TRAINED_WITH, "seed": spec.sim.seed,
                "num_envs": spec.sim.num_envs, "iterations": iteration, "env_steps": int(meta.get("env_steps", 0)),
                "wall_clock_s": wall_clock_s(run.events, iteration),
                "machine": machine or describe_machine(spec.train.device), "device": spec.train.device,
                "preference": bool(meta.get("preference", spec.preference.enabled)),
                "labeller": meta.get("labeller"),
            },
            "policy": {"file": policy_rel, "checkpoint": iteration, "contents": POLICY_CONTENTS,
                       "bytes": (tmp / policy_rel).stat().st_size, **shapes},
            "eval": {"command": _eval_command(name, metric_arg, episodes, used), "file": "eval.json",
                     "episodes": episodes, "randomize": False, "command_m_s": used,
                     "metrics": {label: {"mean": _round(s["mean"]), "std": _round(s["std"]),
                                         "min": _round(s["min"]), "max": _round(s["max"]), "unit": s["unit"]}
                                 for label, s in result["metrics"].items()}},
            "claim": {**claim.model_dump(exclude_none=True, exclude={"bounds"}),
                      "bounds": {k: b.model_dump(exclude_none=True) for k, b in bounds.items()}},
            "files": {rel: zoo.sha256(tmp / rel) for rel in _files(tmp)},
        }
        header = (f"lapp zoo card of {PREFIX}{name}, written by lapp zoo add from checkpoint {iteration} of a "
                  f"{spec.task.name} run.\nNot edited by hand: every use of the entry checks its files against "
                  "[files] (sha256),\nand CI checks [claim] on a short evaluation. training.command and "
                  "training.machine are what\nlapp zoo add was told (the run records neither).")
        (tmp / CARD).write_text(dumps_card(card, header), encoding="utf-8")
        for path in (tmp, *tmp.rglob("*")):  # a shareable artefact: readable by whoever installs lapp
            path.chmod(0o755 if path.is_dir() else 0o644)
        written = read_card(tmp / CARD)
        _same(written, card)
        Entry(name, tmp, "new", written).verify()
        _publish(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    entry = Entry(name, dest, "new", read_card(dest / CARD))
    entry.verify()
    return entry


def _write_run_part(tmp: Path, run: RunDir, spec: Any, source: Path, saved: dict, meta: dict) -> str:
    """The files that make ``tmp`` a run with one complete checkpoint; returns the policy's relative path."""
    import torch

    checkpoint = tmp / "checkpoints" / source.name
    checkpoint.mkdir(parents=True)
    shutil.copyfile(run.spec_file, tmp / "spec.toml")  # the resolved spec as the run saved it
    template = run.path / spec.prompt.template
    if spec.prompt.template and template.is_file():  # the prompt that taught it, and what `lapp train` would read
        (tmp / spec.prompt.template).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(template, tmp / spec.prompt.template)
    weights = {"actor_state_dict": _tensors(saved["actor_state_dict"]),
               "critic_state_dict": _tensors(saved["critic_state_dict"]), "iter": int(saved.get("iter", 0))}
    atomic_write(checkpoint / "policy.pt", lambda fh: torch.save(weights, fh))
    kept = {k: v for k, v in meta.items() if k != "files"}
    (checkpoint / "meta.json").write_text(json.dumps({**kept, "files": ["policy.pt"]}, indent=2) + "\n",
                                          encoding="utf-8")
    (tmp / "latest").write_text(source.name, encoding="utf-8")
    return f"checkpoints/{source.name}/policy.pt"


def _tensors(state: dict) -> dict:
    """Copies that own their storage: saving a view would save the whole buffer it views."""
    return {k: v.detach().clone().contiguous() for k, v in state.items()}


def _files(folder: Path) -> list[str]:
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file() and p.name != CARD)


def _same(written: Card, card: dict[str, Any]) -> None:
    """The TOML read back is the card meant (a writer bug must not ship a card that says something else)."""
    expected = Card.model_validate(card).model_dump_json()
    if written.model_dump_json() != expected:  # JSON: a NaN metric compares equal to itself
        raise RuntimeError("the zoo card did not read back as written")


def _publish(tmp: Path, dest: Path) -> None:
    """Rename the finished entry into place; a replaced entry is moved aside first, then removed."""
    old = dest.with_name(f".old-{dest.name}-{os.getpid()}")
    if dest.exists():
        os.replace(dest, old)
    os.replace(tmp, dest)
    shutil.rmtree(old, ignore_errors=True)
