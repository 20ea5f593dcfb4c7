"""The run logger: every TensorBoard scalar of a run, written from one info dict.

The loop hands over one dict per iteration (the one the live display also gets); its ``rounds`` are the
relabel rounds applied since the last call (``PreferenceSchedule.take_rounds``), each plotted at its own
iteration.  A dict with only ``rounds`` (the initial labels, a job collected after the last iteration) writes
just those.  Before ``open`` (or after ``close``) nothing is written.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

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


class RunLogger:
    def __init__(self, events: Path) -> None:
        self.events = events
        self.writer: Any = None

    def open(self) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(self.events), flush_secs=10)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def log(self, info: Mapping[str, Any]) -> None:
        if self.writer is None:
            return
        for round_info in info.get("rounds", ()):
            self._round(round_info)
        if "env_reward" in info:
            self._iteration(info)

    def _iteration(self, info: Mapping[str, Any]) -> None:
        w, it = self.writer, info["iteration"]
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
        w, it = self.writer, max(0, info["iteration"])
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
