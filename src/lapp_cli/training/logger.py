"""The run logger: every scalar of a run, written from one info dict, to TensorBoard or W&B (``train.logger``).

The loop hands over one dict per iteration (the one the live display also gets); its ``rounds`` are the
relabel rounds applied since the last call (``PreferenceSchedule.take_rounds``), each plotted at its own
iteration.  A dict with only ``rounds`` (the initial labels, a job collected after the last iteration) writes
just those.  Before ``open`` (or after ``close``) nothing is written.

``train.logger = "wandb"`` writes through rsl_rl's own ``WandbLogWriter``, built from the ``logger`` entry of
rsl_rl's train_cfg as rsl_rl's ``Logger`` builds it; that writer keeps the TensorBoard files too.  W&B drops
a value logged at a step older than its newest, so there a round applied iterations after its own (a
background job) is plotted at the iteration whose dict brought it.
"""

from __future__ import annotations

import importlib.util
import os
import types
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from lapp_cli.spec.errors import SpecError
from lapp_cli.spec.loader import resolved_dict
from lapp_cli.spec.models import TaskSpec
from lapp_cli.training.ppo_config import logger_config, rsl_rl_config

WANDB_INSTALL = "pip install 'lapp-cli[wandb]'"
LABEL_COUNTERS = ("errors", "ties", "dropped", "request_errors", "failed_prompts", "failed_rounds",
                  "failed_in_a_row", "usable")
ENV_LOG_PREFIXES = ("/reward/", "/episode/", "/sim/")


def mean_env_logs(logs: Iterable[Mapping[str, Any]]) -> dict[str, float]:
    """Per-key means of the env's per-step ``extras["log"]`` entries that are plotted (reward terms, episode
    statistics, simulator counters; not the per-step reward means the loop plots itself)."""
    merged: dict[str, list[float]] = {}
    for entry in logs:
        for key, value in entry.items():
            if key.startswith(ENV_LOG_PREFIXES) and "step_mean" not in key:
                merged.setdefault(key, []).append(float(value))
    return {key: float(np.mean(values)) for key, values in merged.items()}


def check_logger_ready(spec: TaskSpec) -> None:
    """Before any rollout: the package ``train.logger`` needs is installed (looked up, not imported)."""
    if spec.train.logger == "wandb" and importlib.util.find_spec("wandb") is None:
        raise SpecError(spec.source_file, "train.logger",
                        f"'wandb' needs the wandb package, which is not installed: {WANDB_INSTALL}")


class RunLogger:
    def __init__(self, events: Path, spec: TaskSpec | None = None) -> None:
        self.events, self.spec = events, spec
        self.writer: Any = None
        self.monotonic = False  # the writer drops steps older than its newest (W&B)
        self.newest = 0

    def open(self) -> None:
        if self.spec is not None and self.spec.train.logger != "tensorboard":
            self.writer, self.monotonic = self._service_writer(self.spec), True
            return
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(self.events), flush_secs=10)

    def _service_writer(self, spec: TaskSpec) -> Any:
        """rsl_rl's writer for ``train.logger`` (W&B), with the resolved spec (secrets redacted) as its config."""
        check_logger_ready(spec)
        import wandb
        from rsl_rl.utils import resolve_class

        config = logger_config(spec.train)
        run_folder = self.events.parent
        if "WANDB_DIR" not in os.environ:  # W&B's files stay with the run's, not in the working folder
            wandb.setup(settings=wandb.Settings(root_dir=str(run_folder)))
        writer_class, kwargs = resolve_class(config)
        try:
            writer = writer_class(log_dir=str(self.events), **kwargs)
        except wandb.Error as exc:  # no API key, no network, a project it may not write to
            raise SpecError(None, "train.logger", f"W&B did not start a run: {exc} (or set WANDB_MODE=offline "
                            "and `wandb sync` the run folder's wandb/ later)") from None
        if wandb.run is not None:  # rsl_rl names the run after its log folder, events/ here
            wandb.run.name = f"{run_folder.parent.name}/{run_folder.name}"
        # rsl_rl reads env_cfg.to_dict(); the task spec is the env's config and more
        writer.store_config(types.SimpleNamespace(to_dict=lambda: resolved_dict(spec)),
                            {**rsl_rl_config(spec.ppo), "logger": config})
        return writer

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()  # the TensorBoard files
            if self.monotonic:
                self.writer.stop()  # rsl_rl's LogWriter: finish the W&B run
            self.writer = None

    def _step(self, iteration: int) -> int:
        step = max(iteration, self.newest) if self.monotonic else iteration
        self.newest = max(self.newest, step)
        return step

    def log(self, info: Mapping[str, Any]) -> None:
        if self.writer is None:
            return
        if self.monotonic and "iteration" in info:  # this iteration's rounds go at it, at the earliest
            self.newest = max(self.newest, info["iteration"])
        for round_info in info.get("rounds", ()):
            self._round(round_info)
        if "env_reward" in info:
            self._iteration(info)

    def _iteration(self, info: Mapping[str, Any]) -> None:
        w, it = self.writer, self._step(info["iteration"])
        w.add_scalar("reward/env_step_mean", info["env_reward"], it)
        if info["preference"]:
            w.add_scalar("reward/pref_step_mean", info["pref_reward"], it)
            w.add_scalar("reward/pref_step_std", info["pref_reward_std"], it)
        for name in ("steps_per_s", "collect_s", "update_s", "env_s", "physics_s", "pref_inference_s"):
            w.add_scalar(f"perf/{name}", info[name], it)
        for name, value in info["losses"].items():
            w.add_scalar(f"ppo/{name}", float(value), it)
        for key, value in info["env_log"].items():
            w.add_scalar(key.lstrip("/"), value, it)

    def _round(self, info: Mapping[str, Any]) -> None:
        w, it = self.writer, self._step(max(0, info["iteration"]))
        if "val_accuracy" in info:  # a round that refit the predictor
            w.add_scalar("predictor/val_accuracy", info["val_accuracy"], it)
            w.add_scalar("predictor/train_loss", info["train_loss"], it)
            w.add_scalar("predictor/val_loss", info["val_loss"], it)
            w.add_scalar("predictor/fit_seconds", info["fit_seconds"], it)
        if "reward_offset" in info:  # preference.reward_offset's constant (0 with 'fit')
            w.add_scalar("predictor/reward_offset", info["reward_offset"], it)
        for k in range(4):
            w.add_scalar(f"labels/label_{k}", info["labels"][k], it)
        for name in LABEL_COUNTERS:
            w.add_scalar(f"labels/{name}", info[name], it)
        w.add_scalar("labels/dataset_size", info["dataset_size"], it)
        w.add_scalar("llm/prompt_tokens", info["prompt_tokens"], it)
        w.add_scalar("llm/completion_tokens", info["completion_tokens"], it)
        if info["cost"] is not None:  # an unknown price is not plotted as $0
            w.add_scalar("llm/cost_usd", info["cost"], it)
        if info["agreement"] is not None:
            w.add_scalar("labels/scripted_agreement", info["agreement"], it)
        if "pairs_per_iteration" in info:  # the query schedule (rounds of the loop, not the initial set alone)
            w.add_scalar("queries/pairs_per_iteration", info["pairs_per_iteration"], it)
        if info.get("query_spread") is not None:
            w.add_scalar("queries/member_spread", info["query_spread"], it)
