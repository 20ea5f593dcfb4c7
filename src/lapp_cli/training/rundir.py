"""Run directories: ``runs/<task>/<date-time>_<seed>/`` with the resolved spec, events and checkpoints.

Layout::

    spec.toml                 resolved task spec (secrets redacted): what eval/play/export rebuild from
    events/                   TensorBoard event files
    checkpoints/<iterations>/ policy.pt (rsl_rl format), predictor/, dataset.npz, pending.npz, trainer.pt,
                              meta.json — each checkpoint folder is complete before it gets its final name
    latest                    name of the newest complete checkpoint, written last (a hint: see below)
    lock                      while a process writes the run: its PID and host (``runlock``)

Checkpoints are named by the number of PPO iterations completed (000050 = after 50 iterations).

A checkpoint is written into a hidden ``.tmp-*`` folder and renamed into place, and ``latest`` is replaced
atomically afterwards, so a crash (even SIGKILL) leaves the previous checkpoint intact.  A checkpoint is
*complete* when its ``meta.json`` is a readable object whose ``iteration`` matches the folder name and
every file it lists under ``files`` (older checkpoints: ``policy.pt`` and ``trainer.pt``) is there and not
empty.  The newest complete checkpoint is the run's latest, whatever ``latest`` says: the pointer can
be lost or damaged, the checkpoints it names deleted, and nothing of the run is lost.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from lapp_cli.io import atomic_write_text, load_tensors, read_json
from lapp_cli.spec.errors import SpecError
from lapp_cli.training.runlock import RunLock

REQUIRED = ("policy.pt", "trainer.pt")  # what every checkpoint holds, also those written before ``files``
TMP_PREFIX = ".tmp-"


def is_run(path: Path) -> bool:
    return (path / "spec.toml").is_file() and (path / "checkpoints").is_dir()


def _listed_files(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file() and p.name != "meta.json")


class RunDir:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @classmethod
    def create(cls, root: str | Path, task: str, seed: int, spec_toml: str) -> RunDir:
        """A new, empty run folder under ``root/task``; never an existing folder, never inside a run."""
        root = Path(root)
        for folder in (root / task, *(root / task).parents):  # runs nested in a run would mix their files
            if is_run(folder):
                raise SpecError(root, "train.run_dir", f"is inside the existing run {folder}; give the root "
                                "folder of runs (e.g. runs), or continue that run with --resume")
        stamp = time.strftime("%Y%m%d-%H%M%S")
        base = root / task
        try:
            base.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # what check_writable cannot foresee (a read-only mount, /proc)
            raise SpecError(root, "train.run_dir", f"cannot create {base} ({exc.strerror or type(exc).__name__})"
                            ) from None
        n = 0
        while True:  # exist_ok=False: a folder made by someone else in the meantime is never reused
            path = base / (f"{stamp}_{seed}" if n == 0 else f"{stamp}-{n}_{seed}")
            try:
                path.mkdir()
                break
            except FileExistsError:
                n += 1
        (path / "checkpoints").mkdir()
        (path / "events").mkdir()
        atomic_write_text(path / "spec.toml", spec_toml)
        return cls(path)

    @classmethod
    def find(cls, run: str | Path, root: str | Path = "runs", task: str | None = None) -> RunDir:
        """A run folder by path, ``latest``: the newest run under ``root`` (for ``task`` if given), or
        ``zoo:NAME``: a pretrained policy of the zoo, read as a run with one checkpoint (``lapp_cli.zoo``)."""
        if str(run).startswith("zoo:"):  # the one place a zoo name becomes a run: its files checked first
            from lapp_cli.zoo.entries import find_run  # why: a ZooRun subclasses RunDir (a cycle)

            return find_run(str(run))
        if str(run) != "latest":
            path = Path(run)
            try:
                exists, folder = path.exists(), path.is_dir()
            except (OSError, ValueError):  # a name the OS rejects
                exists = folder = False
            if not exists:
                raise SpecError(path, None, "does not exist; expected a run folder (runs/<task>/<stamp>_<seed>), "
                                "'latest' or zoo:NAME (lapp zoo list)")
            if not folder:
                raise SpecError(path, None, "is a file; expected a run folder (runs/<task>/<stamp>_<seed>)")
            if not (path / "spec.toml").is_file():
                raise SpecError(path, None, "not a run directory (no spec.toml)")
            return cls(path)
        pattern = f"{task}/*/spec.toml" if task else "*/*/spec.toml"
        runs = sorted(Path(root).glob(pattern), key=lambda p: p.stat().st_mtime)
        if not runs:
            of = f" of task {task!r}" if task else ""
            raise SpecError(None, None, f"no runs{of} under {Path(root)}/ yet; train one first, e.g. "
                            f"lapp train {task or 'plane'}")
        return cls(runs[-1].parent)

    @property
    def label(self) -> str:
        """How messages and ``--json`` name the run: its path as given (``zoo:NAME`` for a zoo entry)."""
        return str(self.path)

    @property
    def reference(self) -> str:
        """What names the run from anywhere later (a warm start's ``train.init_from``): its absolute path."""
        return str(self.path.resolve())

    @property
    def outputs(self) -> Path:
        """Where videos, plots and exports go unless a flag says otherwise: inside the run."""
        return self.path

    @property
    def spec_file(self) -> Path:
        return self.path / "spec.toml"

    @property
    def events(self) -> Path:
        return self.path / "events"

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    def lock(self, log: Callable[[str], None] = print) -> RunLock:
        """The run's writer lock (``with run.lock(): ...``); a second writer gets a SpecError."""
        return RunLock(self.path / "lock", log)

    # ------------------------------------------------------------------ reading checkpoints
    def checkpoint_folders(self) -> list[Path]:
        """Every published checkpoint folder, oldest first (hidden ``.tmp-*`` folders are not)."""
        if not self.checkpoints.is_dir():
            return []
        return sorted(p for p in self.checkpoints.iterdir() if p.is_dir() and p.name.isdigit())

    def incomplete_reason(self, folder: Path) -> str | None:
        """Why checkpoint ``folder`` cannot be used, or None when it is complete."""
        problem = self._incomplete_file(folder)
        return None if problem is None else " ".join(problem)

    @staticmethod
    def _incomplete_file(folder: Path) -> tuple[str, str] | None:
        """The file that makes checkpoint ``folder`` unusable and what is wrong with it, or None."""
        try:
            meta = json.loads((folder / "meta.json").read_text(encoding="utf-8"))
        except FileNotFoundError:
            return "meta.json", "is missing"
        except (OSError, UnicodeDecodeError, ValueError, RecursionError):
            return "meta.json", "is damaged"
        if not isinstance(meta, dict) or meta.get("iteration") != int(folder.name):
            return "meta.json", "does not describe this checkpoint"
        files = meta.get("files", list(REQUIRED))
        if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
            return "meta.json", "has no valid file list"
        for name in files:
            file = folder / name
            if ".." in Path(name).parts or not file.is_file() or file.stat().st_size == 0:
                return name, "is missing or empty"
        return None

    def latest_checkpoint(self) -> Path | None:
        """The newest complete checkpoint, or None (see ``resume_point`` for why one was chosen)."""
        return self.resume_point(strict=False)[0]

    def resume_point(self, strict: bool = True) -> tuple[Path | None, str | None]:
        """The newest complete checkpoint and, when it is not simply what ``latest`` names, why it was chosen.

        ``strict``: a run with checkpoint folders none of which is complete is a SpecError (starting at
        iteration 0 would overwrite them)."""
        folders = self.checkpoint_folders()
        reasons = {f.name: self.incomplete_reason(f) for f in folders}
        complete = [f for f in folders if reasons[f.name] is None]
        skipped = [f"{name} ({why})" for name, why in reasons.items() if why is not None]
        if not complete:
            if folders and strict:
                raise SpecError(self.checkpoints, None, f"no complete checkpoint ({'; '.join(skipped)})")
            return None, ("the run has no checkpoint yet: starting at iteration 0" if not folders else None)
        chosen = complete[-1]
        pointer = self.path / "latest"
        try:
            named = pointer.read_text(encoding="utf-8").strip()
        except FileNotFoundError:
            named = None
        except (OSError, UnicodeDecodeError):
            named = "(unreadable)"
        skipped_newer = [name for name, why in reasons.items() if why is not None and name > chosen.name]
        newer = [f"{name} ({reasons[name]})" for name in skipped_newer]
        if named == chosen.name and not newer:
            return chosen, None
        # a pointer to a skipped checkpoint is explained by that checkpoint's reason
        why = [] if named == chosen.name or named in skipped_newer else [
            "'latest' is missing" if named is None else f"'latest' names {named[:40]!r}"]
        why += [f"skipped {s}" for s in newer]
        return chosen, f"using checkpoint {chosen.name}, the newest complete one: " + "; ".join(why)

    def checkpoint(self, which: str | int = "latest") -> Path:
        return self.select_checkpoint(which)[0]

    def select_checkpoint(self, which: str | int = "latest") -> tuple[Path, str | None]:
        """The checkpoint ``which`` names and, for ``latest``, why it is not simply the newest folder (what
        ``resume_point`` says, the same choice a resume makes: damaged newer ones skipped).  A number names
        one checkpoint: an incomplete one is refused, naming its bad file."""
        if str(which) == "latest":
            found, note = self.resume_point()  # strict: damaged checkpoints are named
            if found is None:
                raise SpecError(self.path, None, "run has no checkpoint yet")
            return found, note
        try:
            number = int(which)
        except ValueError:
            raise SpecError(None, "--checkpoint", f"expected a number of iterations or 'latest', not "
                            f"{str(which)[:40]!r}") from None
        path = self.checkpoints / f"{number:06d}"
        if not path.is_dir():
            have = ", ".join(str(int(p.name)) for p in self.checkpoint_folders()) or "none"
            raise SpecError(self.path, "--checkpoint", f"no checkpoint {which} (have: {have})")
        problem = self._incomplete_file(path)
        if problem is not None:
            newest = self.latest_checkpoint()
            other = f"; the newest complete one is {int(newest.name)}" if newest is not None else ""
            raise SpecError(path / problem[0], None, f"checkpoint {number} is incomplete: {' '.join(problem)}"
                            f"{other}")
        return path, None

    # ------------------------------------------------------------------ writing checkpoints
    def clean_temporary(self) -> list[Path]:
        """Remove ``.tmp-*`` folders a killed save left behind (call only while holding the lock)."""
        stale = [p for p in self.checkpoints.glob(f"{TMP_PREFIX}*")] if self.checkpoints.is_dir() else []
        for path in stale:
            shutil.rmtree(path, ignore_errors=True)
        return stale

    def write_checkpoint(self, iteration: int, fill: Callable[[Path], None], meta: dict) -> Path:
        """Create ``checkpoints/<iteration>`` by calling ``fill(tmp_dir)``; publish it atomically."""
        name = f"{iteration:06d}"
        tmp = self.checkpoints / f"{TMP_PREFIX}{name}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        fill(tmp)
        meta = {"iteration": iteration, **meta, "files": _listed_files(tmp)}  # what "complete" checks
        atomic_write_text(tmp / "meta.json", json.dumps(meta, indent=2))
        final = self.checkpoints / name
        old = self.checkpoints / f"{TMP_PREFIX}old-{name}-{os.getpid()}"
        if final.exists():  # moved aside, not deleted first: a crash here still leaves a checkpoint
            os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
        atomic_write_text(self.path / "latest", name)
        return final


# ------------------------------------------------------------------ loading what a checkpoint holds
def read_meta(checkpoint: Path) -> dict:
    meta = read_json(checkpoint / "meta.json", "checkpoint metadata")
    if not isinstance(meta.get("iteration"), int):
        raise SpecError(checkpoint / "meta.json", "iteration", "expected the number of iterations completed")
    return meta


def load_runner_state(runner: object, path: Path, load_cfg: dict | None = None) -> dict:
    """Load an rsl_rl ``policy.pt`` into ``runner`` without rsl_rl's ``runner.load``, which unpickles with
    ``weights_only=False`` (a crafted file would run code).  What ``runner.load`` does, otherwise."""
    saved = load_tensors(path, "policy checkpoint")
    try:
        load_iteration = runner.alg.load(saved, load_cfg, True)  # type: ignore[attr-defined]
    except KeyError as exc:
        raise SpecError(path, None, f"not an rsl_rl policy checkpoint (no {exc.args[0]!r})") from None
    except (RuntimeError, ValueError, TypeError, AttributeError) as exc:
        # "Error(s) in loading state_dict ... size mismatch for mlp.0.weight: ..." on many lines: keep one
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        detail = next((line for line in lines if "mismatch" in line or "Missing" in line), lines[0] if lines else "")
        raise SpecError(path, None, "does not fit the networks of this spec (was ppo.actor_hidden, critic_hidden "
                        f"or the observation changed?): {detail[:300]}") from None
    if load_iteration:
        iteration = saved.get("iter")
        if not isinstance(iteration, int):
            raise SpecError(path, "iter", "expected the iteration number")
        runner.current_learning_iteration = iteration  # type: ignore[attr-defined]
    return saved
