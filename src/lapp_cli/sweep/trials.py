"""A sweep's trials and its folder.

    SWEEP/sweep.toml            the sweep file as it was run
    SWEEP/index.json            the trial ids, in order
    SWEEP/trials/ID/trial.json  task, setting, seed, overrides, state, run folder, training sessions
    SWEEP/trials/ID/eval.json   the evaluated checkpoints: iteration, env steps, minutes, metrics
    SWEEP/trials/ID/runs/       the trial's run folder (lapp train --run-dir)

Every file is written atomically and read as untrusted data (a damaged one is a SpecError naming it).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from lapp_cli.io import atomic_write_text, read_json
from lapp_cli.spec.errors import SpecError
from lapp_cli.sweep.spec import SweepSpec

STATES = ("pending", "training", "stopped", "trained", "evaluated", "failed")


@dataclass
class Trial:
    id: str
    task: str
    setting: str
    seed: int
    overrides: list[str]  # the sweep's set, then the setting's
    state: str = "pending"
    run: str | None = None
    sessions: list[list[float | None]] = field(default_factory=list)  # [start, end] epoch s of each training
    error: str | None = None
    spec_digest: str | None = None  # what it trains (commands.spec_digest); None: a trial from before digests

    def active_seconds(self, until: float) -> float:
        """Seconds spent training before ``until`` (epoch s), over every session (resumes add up)."""
        total = 0.0
        for start, end in self.sessions:
            stop = min(until, end if end is not None else until)
            total += max(0.0, stop - float(start))  # type: ignore[arg-type]
        return total


def expand(spec: SweepSpec) -> list[Trial]:
    """Tasks x settings x seeds, in that order (a setting that names its tasks only on those); ids are
    TASK-SETTING-sSEED."""
    trials = []
    for task, setting, overrides in spec.cells():
        for seed in spec.sweep.seeds:
            trials.append(Trial(id=f"{Path(task).stem}-{setting}-s{seed}", task=task, setting=setting,
                                seed=seed, overrides=[*spec.sweep.set, *overrides]))
    ids = [t.id for t in trials]
    twice = sorted({i for i in ids if ids.count(i) > 1})
    if twice:
        raise SpecError(None, "sweep.tasks", f"two tasks give the same trial id {twice[0]!r}: use distinct file names")
    return trials


class SweepDir:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    def trial_dir(self, trial_id: str) -> Path:
        return self.path / "trials" / trial_id

    @property
    def index_file(self) -> Path:
        return self.path / "index.json"

    def is_sweep(self) -> bool:
        return self.index_file.is_file()

    def trial_ids(self) -> list[str]:
        index = read_json(self.index_file, "sweep index")
        ids = index.get("trials")
        if not isinstance(ids, list) or not all(isinstance(i, str) and i and "/" not in i and not i.startswith(".")
                                                for i in ids):
            raise SpecError(self.index_file, "trials", "expected a list of trial ids")
        return ids

    def create(self, sweep_text: str, trials: list[Trial]) -> list[Trial]:
        """Write the index and every new trial; an existing trial is kept (its state, its run) when it is the
        same task, setting, seed and overrides, and refused otherwise (a changed sweep file would mix results)."""
        self.path.mkdir(parents=True, exist_ok=True)
        out = []
        for trial in trials:
            path = self.trial_dir(trial.id) / "trial.json"
            old = self.load(trial.id) if path.is_file() else None
            if old is not None:
                if (old.task, old.setting, old.seed, old.overrides) != (trial.task, trial.setting, trial.seed,
                                                                        trial.overrides):
                    raise SpecError(path, None, f"trial {trial.id} ran with other settings ({old.overrides}); use "
                                    "another sweep name or folder for the changed sweep")
                if None not in (old.spec_digest, trial.spec_digest) and old.spec_digest != trial.spec_digest:
                    if old.run is not None or old.state != "pending":
                        raise SpecError(path, None, f"trial {trial.id} trained on another version of task "
                                        f"{trial.task!r} (its resolved spec changed since): use another --dir for "
                                        "the changed task")
                    old = None  # never trained: it trains the new spec
            if old is None:
                self.save(trial)
            out.append(trial if old is None else old)
        known = self.trial_ids() if self.is_sweep() else []
        ids = known + [t.id for t in trials if t.id not in known]
        atomic_write_text(self.path / "sweep.toml", sweep_text)
        atomic_write_text(self.index_file, json.dumps({"trials": ids}, indent=1))
        return out

    def save(self, trial: Trial) -> None:
        folder = self.trial_dir(trial.id)
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(folder / "trial.json", json.dumps(asdict(trial), indent=1))

    def load(self, trial_id: str) -> Trial:
        path = self.trial_dir(trial_id) / "trial.json"
        data = read_json(path, "sweep trial")
        try:
            trial = Trial(**data)
            ok = (isinstance(trial.seed, int) and trial.state in STATES and isinstance(trial.overrides, list)
                  and (trial.spec_digest is None or isinstance(trial.spec_digest, str))
                  and all(isinstance(o, str) for o in trial.overrides)
                  and isinstance(trial.sessions, list)
                  and all(isinstance(s, list) and len(s) == 2 and isinstance(s[0], (int, float))
                          and (s[1] is None or isinstance(s[1], (int, float))) for s in trial.sessions))
        except TypeError as exc:
            raise SpecError(path, None, f"not a sweep trial ({str(exc)[:80]})") from None
        if not ok:
            raise SpecError(path, None, "not a sweep trial (bad seed, state, overrides or sessions)")
        return trial

    def load_eval(self, trial_id: str) -> list[dict[str, Any]]:
        """The evaluated checkpoints, oldest first ([] when none is evaluated yet)."""
        path = self.trial_dir(trial_id) / "eval.json"
        if not path.is_file():
            return []
        rows = read_json(path, "trial evaluation").get("checkpoints")
        if not isinstance(rows, list) or not all(isinstance(r, dict) and isinstance(r.get("iteration"), int)
                                                 and isinstance(r.get("metrics"), dict) for r in rows):
            raise SpecError(path, "checkpoints", "expected a list of {iteration, metrics, ...}")
        return sorted(rows, key=lambda r: r["iteration"])

    def save_eval(self, trial_id: str, rows: list[dict[str, Any]]) -> None:
        atomic_write_text(self.trial_dir(trial_id) / "eval.json",
                          json.dumps({"checkpoints": sorted(rows, key=lambda r: r["iteration"]),
                                      "written_at": time.strftime("%Y-%m-%dT%H:%M:%S")}, indent=1))
