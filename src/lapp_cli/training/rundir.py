"""Run directories: ``runs/<task>/<date-time>_<seed>/`` with the resolved spec, events and checkpoints.

Layout::

    spec.toml                 resolved task spec (secrets redacted): what eval/play/export rebuild from
    events/                   TensorBoard event files
    checkpoints/<iterations>/ policy.pt (rsl_rl format), predictor/, dataset.npz, pending.npz, trainer.pt,
                              meta.json — each checkpoint folder is complete before it gets its final name
    latest                    name of the newest complete checkpoint, written last

Checkpoints are named by the number of PPO iterations completed (000050 = after 50 iterations).

A checkpoint is written into a hidden temporary folder and renamed into place, and ``latest`` is replaced
atomically afterwards, so a crash (even SIGKILL) leaves the previous checkpoint intact and ``latest``
pointing at a complete one.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from lapp_cli.io import atomic_write_text
from lapp_cli.spec.errors import SpecError


class RunDir:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    @classmethod
    def create(cls, root: str | Path, task: str, seed: int, spec_toml: str) -> RunDir:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        base = Path(root) / task
        path = base / f"{stamp}_{seed}"
        n = 1
        while path.exists():  # two runs started in the same second
            path = base / f"{stamp}-{n}_{seed}"
            n += 1
        (path / "checkpoints").mkdir(parents=True)
        (path / "events").mkdir()
        atomic_write_text(path / "spec.toml", spec_toml)
        return cls(path)

    @classmethod
    def find(cls, run: str | Path, root: str | Path = "runs", task: str | None = None) -> RunDir:
        """A run folder by path, or ``latest``: the newest run under ``root`` (for ``task`` if given)."""
        if str(run) != "latest":
            path = Path(run)
            if not (path / "spec.toml").is_file():
                raise SpecError(path, None, "not a run directory (no spec.toml)")
            return cls(path)
        pattern = f"{task}/*/spec.toml" if task else "*/*/spec.toml"
        runs = sorted(Path(root).glob(pattern), key=lambda p: p.stat().st_mtime)
        if not runs:
            raise SpecError(root, None, "no runs found to resume" + (f" for task {task!r}" if task else ""))
        return cls(runs[-1].parent)

    @property
    def spec_file(self) -> Path:
        return self.path / "spec.toml"

    @property
    def events(self) -> Path:
        return self.path / "events"

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    def latest_checkpoint(self) -> Path | None:
        pointer = self.path / "latest"
        if not pointer.is_file():
            return None
        target = self.checkpoints / pointer.read_text().strip()
        return target if (target / "meta.json").is_file() else None

    def checkpoint(self, which: str | int = "latest") -> Path:
        if str(which) == "latest":
            found = self.latest_checkpoint()
            if found is None:
                raise SpecError(self.path, None, "run has no checkpoint yet")
            return found
        path = self.checkpoints / f"{int(which):06d}"
        if not (path / "meta.json").is_file():
            have = ", ".join(str(int(p.name)) for p in sorted(self.checkpoints.glob("[0-9]*"))) or "none"
            raise SpecError(self.path, "--checkpoint", f"no checkpoint {which} (have: {have})")
        return path

    def write_checkpoint(self, iteration: int, fill: Callable[[Path], None], meta: dict) -> Path:
        """Create ``checkpoints/<iteration>`` by calling ``fill(tmp_dir)``; publish it atomically."""
        name = f"{iteration:06d}"
        tmp = self.checkpoints / f".tmp-{name}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        fill(tmp)
        atomic_write_text(tmp / "meta.json", json.dumps({"iteration": iteration, **meta}, indent=2))
        final = self.checkpoints / name
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        atomic_write_text(self.path / "latest", name)
        return final
