"""The checkpointer: one folder per save (``checkpoints/<iterations done>/``) and its restore.

A checkpoint holds the rsl_rl runner (``policy.pt``: networks, optimizer, iteration), the predictor
ensemble, the FIFO dataset, the pending pairs (a running relabel job's included), ``trainer.pt`` (the torch,
numpy and python RNG states, the run's counters, the pair-id counter, whether a job was running) and
``meta.json`` (the counters for people and ``lapp eval``).  Restoring reads every file as data only.
"""

from __future__ import annotations

import random
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lapp_cli.io import atomic_write, load_tensors
from lapp_cli.pairs import PairSet
from lapp_cli.predictor import PreferenceReward
from lapp_cli.spec.errors import SpecError
from lapp_cli.spec.models import TaskSpec
from lapp_cli.training.rundir import RunDir, load_runner_state, read_meta
from lapp_cli.training.schedule import PreferenceSchedule


class Checkpointer:
    def __init__(self, spec: TaskSpec, run: RunDir) -> None:
        self.spec, self.run = spec, run
        self.rng = np.random.default_rng(spec.sim.seed)  # the run's numpy generator, kept across resumes

    def save(self, iteration: int, runner: Any, schedule: PreferenceSchedule) -> Path:
        """Checkpoint after ``iteration`` (the last completed one); named by iterations completed."""
        model, dataset, pending, schedule_state = schedule.checkpoint_parts()

        def fill(tmp: Path) -> None:
            runner.current_learning_iteration = iteration
            runner.save(str(tmp / "policy.pt"), infos={"task": self.spec.task.name})
            if model is not None:
                model.save(tmp / "predictor")
            if dataset is not None:
                dataset.save(tmp / "dataset.npz")
            if pending is not None:
                pending.save(tmp / "pending.npz")
            state = {"torch_rng": torch.get_rng_state(), "numpy_rng": self.rng.bit_generator.state,
                     "python_rng": random.getstate(), **schedule_state}
            atomic_write(tmp / "trainer.pt", lambda fh: torch.save(state, fh))

        t, enabled = schedule.totals, schedule.enabled
        meta = {"task": self.spec.task.name, "env_steps": t.env_steps, "refits": t.refits, "labels": t.labels,
                "labels_usable": t.usable, "pairs_labelled": t.pairs_labelled, "dropped": t.dropped,
                "request_errors": t.request_errors, "failed_prompts": t.failed_prompts,
                "unreadable_replies": t.errors, "failed_rounds": t.failed_rounds,
                "failed_rounds_in_a_row": t.failed_in_a_row,
                "cost_usd": t.cost, "cost_known": t.cost_known,  # null, never 0, when a price is unknown
                "preference": enabled, "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "labeller": self.spec.llm.labeller if enabled else None}
        return self.run.write_checkpoint(iteration + 1, fill, meta)

    def restore(self, checkpoint: Path, runner: Any, schedule: PreferenceSchedule) -> int:
        """Load everything a checkpoint holds; returns its last completed iteration.

        Every file is read as data only (no unpickling of objects): a damaged or crafted file is a
        SpecError naming it."""
        meta = read_meta(checkpoint)
        load_runner_state(runner, checkpoint / "policy.pt")
        iteration = int(meta["iteration"]) - 1
        self._restore_state(load_tensors(checkpoint / "trainer.pt", "trainer state"), checkpoint / "trainer.pt",
                            schedule)
        # PairSet.load refuses a damaged file itself with one line naming it (PairsFileError, a SpecError)
        dataset = PairSet.load(checkpoint / "dataset.npz") if (checkpoint / "dataset.npz").is_file() else None
        pending = PairSet.load(checkpoint / "pending.npz") if (checkpoint / "pending.npz").is_file() else None
        model = (PreferenceReward.load(checkpoint / "predictor")
                 if schedule.listener is not None and (checkpoint / "predictor").is_dir() else None)
        schedule.load_pairs(dataset, pending, model)
        return iteration

    def _restore_state(self, state: Mapping[str, Any], path: Path, schedule: PreferenceSchedule) -> None:
        try:
            torch.set_rng_state(state["torch_rng"])
            self.rng.bit_generator.state = state["numpy_rng"]
            random.setstate(state["python_rng"])
            schedule.load_state(state)
        except KeyError as exc:
            raise SpecError(path, None, f"damaged trainer state: no {str(exc.args[0])[:40]!r}") from None
        except (TypeError, ValueError, RuntimeError, OverflowError) as exc:
            raise SpecError(path, None, f"damaged trainer state ({type(exc).__name__}: {str(exc)[:80]})") from None
