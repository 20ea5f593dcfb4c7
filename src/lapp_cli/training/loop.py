"""The LAPP loop (paper Algorithm 2) as one readable path, over rsl_rl's PPO.

    initial rollout -> label initial pairs -> fit predictor
    for each iteration:
        rollout num_steps_per_env steps, r = r_E + beta * r_p      (rsl_rl PPO: act / process_env_step)
        PPO update                                                (rsl_rl PPO: compute_returns / update)
        capture pairs_per_iteration pairs from this iteration's segments into the pending buffer
        every relabel_interval iterations: label pending pairs, FIFO into the dataset, refit, swap predictor
        every save_interval iterations: checkpoint

Labelling and refitting run in a background thread by default (``preference.background``): PPO goes on
with the current predictor and the new one is swapped in at the first iteration boundary after the job
finishes.  With ``background = false`` the job runs inline, which makes runs reproducible step for step.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import io
import random
import signal
import time
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lapp_cli.pairs import PairSet
from lapp_cli.spec.errors import SpecError
from lapp_cli.spec.models import TaskSpec
from lapp_cli.training.rundir import RunDir, load_runner_state, read_meta


class TrainingError(RuntimeError):
    """A run cannot go on (e.g. no usable labels); the CLI prints it in one line and exits 1."""


class LabellingFailed(TrainingError):
    """``llm.on_failure = "stop"``: too many relabel rounds in a row without a usable label.  The trainer
    writes a checkpoint first; ``checkpoint`` is where."""

    checkpoint: Path | None = None


@dataclass
class RelabelResult:
    iteration: int
    labelled: PairSet
    dataset: PairSet
    model: Any  # PreferenceReward
    report: Any  # FitReport
    batch: Any  # LabelBatch
    label_seconds: float
    fit_seconds: float

    @property
    def usable(self) -> int:
        """New pairs with a usable label; 0 makes this a failed round (model and report are then None)."""
        return int(self.labelled.labelled.sum())


@dataclass
class Totals:
    """What the run has spent and gathered so far (kept in checkpoints)."""

    labels: list[int] = field(default_factory=lambda: [0, 0, 0, 0])
    errors: int = 0  # replies that were not a valid label list
    ties: int = 0
    dropped: int = 0  # pairs sent for labelling that got no usable label
    pairs_labelled: int = 0  # pairs sent for labelling (usable + dropped)
    request_errors: int = 0  # requests that failed after all retries (timeouts, rate limits, HTTP errors)
    failed_prompts: int = 0  # prompts without one valid reply
    failed_rounds: int = 0  # relabel rounds without one usable new label
    failed_in_a_row: int = 0  # ... of them since the last round that gave labels
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float = 0.0
    cost_known: bool = True
    refits: int = 0
    env_steps: int = 0

    @property
    def usable(self) -> int:
        return self.pairs_labelled - self.dropped

    @property
    def cost(self) -> float | None:
        """Dollars spent; None when any of it is unknown (never report an unknown price as $0)."""
        return self.cost_usd if self.cost_known else None

    @classmethod
    def from_state(cls, state: Mapping[str, Any]) -> Totals:
        """From a checkpoint's ``totals``; fields it lacks (older checkpoints) start at 0."""
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name not in state:
                continue
            value = state[f.name]
            if not _same_kind(value, getattr(cls(), f.name)):
                raise TypeError(f"totals.{f.name} is {type(value).__name__}")
            values[f.name] = value
        return cls(**values)

    def add(self, batch: Any) -> None:
        counts = batch.counts
        self.labels = [a + b for a, b in zip(self.labels, counts.final, strict=True)]
        self.errors += counts.errors
        self.ties += counts.ties
        self.dropped += counts.dropped
        self.pairs_labelled += counts.pairs
        self.request_errors += counts.request_errors
        self.failed_prompts += counts.failed_prompts
        self.prompt_tokens += batch.prompt_tokens
        self.completion_tokens += batch.completion_tokens
        if batch.cost_usd is None:
            self.cost_known = False
        else:
            self.cost_usd += batch.cost_usd


def _same_kind(value: Any, default: Any) -> bool:
    """A checkpoint's value can stand where the default stood (a crafted file cannot smuggle in objects)."""
    if isinstance(default, list):
        return isinstance(value, list) and len(value) == len(default) and all(type(v) is int for v in value)
    if type(default) is float:
        return type(value) in (int, float)
    return type(value) is type(default)


def fifo(dataset: PairSet | None, new: PairSet, size: int) -> PairSet:
    """The latest ``size`` usable labelled pairs of dataset + new (older pairs drop out)."""
    usable = new.subset(np.flatnonzero(new.labelled))
    merged = usable if dataset is None or len(dataset) == 0 else PairSet.concat([dataset, usable])
    return merged.subset(np.arange(max(0, len(merged) - size), len(merged)))


def relabel_and_fit(labeller: Any, pairs: PairSet, dataset: PairSet | None, spec: TaskSpec, seed: int,
                    iteration: int) -> RelabelResult:
    """Label ``pairs``, push them into the FIFO dataset, fit a fresh ensemble. Runs in a worker thread."""
    from lapp_cli.labels import LabelContext
    from lapp_cli.predictor import fit_pairs

    start = time.perf_counter()
    batch = labeller.label(pairs, LabelContext(iteration=iteration))
    labelled = batch.apply(pairs)
    new_dataset = fifo(dataset, labelled, spec.preference.dataset_size)
    mid = time.perf_counter()
    if dataset is not None and len(dataset) >= 2 and not labelled.labelled.any():
        # nothing new to learn from: refitting the same dataset would only reshuffle the predictor
        return RelabelResult(iteration, labelled, dataset, None, None, batch, mid - start, 0.0)
    if new_dataset.labelled.sum() < 2:
        counts = batch.counts
        raise TrainingError(f"only {int(new_dataset.labelled.sum())} usable labelled pairs, cannot fit the "
                            f"preference predictor (labeller {batch.labeller}: {counts.request_errors} failed "
                            f"requests, {counts.errors} unreadable replies, {counts.failed_prompts} failed prompts"
                            + (f"; {'; '.join(batch.notes)}" if batch.notes else "") + ")")
    model, report = fit_pairs(new_dataset, spec.preference, spec.state, spec.observation, seed=seed)
    return RelabelResult(iteration, labelled, new_dataset, model, report, batch, mid - start,
                         time.perf_counter() - mid)


class Trainer:
    """Owns the env, the PPO runner and the preference machinery of one run."""

    def __init__(self, spec: TaskSpec, run: RunDir, on_iteration: Callable[[dict[str, Any]], None] | None = None,
                 log: Callable[[str], None] = print) -> None:
        from rsl_rl.runners import OnPolicyRunner

        from lapp_cli.env import TaskEnv
        from lapp_cli.training.ppo_config import rsl_rl_config
        from lapp_cli.training.preference import PreferenceListener, SegmentListener
        from lapp_cli.training.vecenv import LappVecEnv

        torch.set_num_threads(spec.train.torch_threads)
        self.spec, self.run, self.log = spec, run, log
        self.on_iteration = on_iteration
        seed = spec.sim.seed
        torch.manual_seed(seed)
        random.seed(seed)
        self.rng = np.random.default_rng(seed)
        self.device = spec.train.device
        self.env = TaskEnv(spec, device=self.device)
        pref = spec.preference
        self.pref_enabled = pref.enabled
        self.pref_listener: PreferenceListener | None = None
        self.buffer = None
        self.labeller = None
        if pref.enabled:
            from lapp_cli.segments import buffer_for

            self.buffer = buffer_for(spec, self.env.num_envs)
            self.env.listeners.append(SegmentListener(self.buffer))
            self.pref_listener = PreferenceListener(self.env.num_envs, pref.beta)
            self.env.listeners.append(self.pref_listener)
        self.vecenv = LappVecEnv(self.env, self.pref_listener, device=self.device)
        with contextlib.redirect_stdout(io.StringIO()):  # rsl_rl prints both networks; we keep stdout ours
            self.runner = OnPolicyRunner(self.vecenv, rsl_rl_config(spec.ppo, spec.train.save_interval),
                                         log_dir=None, device=self.device)
        self.dataset: PairSet | None = None
        self.pending: list[PairSet] = []
        self.inflight: tuple[concurrent.futures.Future[RelabelResult], PairSet] | None = None
        self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="lapp-relabel")
        self.totals = Totals()
        self.iteration = -1  # last completed PPO iteration
        self.last_report: Any = None
        self.last_batch: Any = None
        self.writer = None
        self._next_pair_id = 0  # run-unique pair ids (the label cache and resume key on them)
        self._relabel_on_resume = False  # a checkpoint was written while a relabel job was running

    # ------------------------------------------------------------------ setup
    def _make_labeller(self) -> None:
        from lapp_cli.labels import make_labeller

        if self.pref_enabled and self.labeller is None:
            self.labeller = make_labeller(self.spec, spent_usd=self.totals.cost_usd)

    def _open_writer(self) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(self.run.events), flush_secs=10)

    def initial_dataset(self) -> None:
        """Roll out the initial policy, sample and label the initial pairs, fit the first predictor."""
        assert self.buffer is not None
        pref = self.spec.preference
        policy = self.runner.alg.get_policy()
        obs = self.vecenv.get_observations()
        wanted, gathered, rollout = pref.initial_pairs, [], 0
        self.log(f"initial rollout: gathering {wanted} segment pairs with the initial policy")
        while sum(len(p) for p in gathered) < wanted:
            with torch.inference_mode():
                for _ in range(self.spec.prompt.segment_length):
                    obs, _, _, _ = self.vecenv.step(policy(obs, stochastic_output=True))
            rollout += 1
            available = self.buffer.end_iteration(-rollout)
            take = min(wanted - sum(len(p) for p in gathered), available // 2)
            if take > 0:
                gathered.append(self.buffer.sample_pairs(take, source="latest", iteration=-rollout))
            if rollout > 50 * max(1, wanted // max(1, self.env.num_envs)):
                raise TrainingError("the initial rollout produced too few segments; raise num_envs or lower "
                                "preference.initial_pairs")
        self.totals.env_steps += rollout * self.spec.prompt.segment_length * self.env.num_envs
        pairs = self._with_fresh_ids(PairSet.concat(gathered))
        self._apply(relabel_and_fit(self.labeller, pairs, None, self.spec, self.spec.sim.seed, -1))

    def _with_fresh_ids(self, pairs: PairSet) -> PairSet:
        """Stable, run-unique pair ids (the label cache and resume key on them)."""
        start = self._next_pair_id
        pairs.pair_id = np.arange(start, start + len(pairs), dtype=np.int64)
        self._next_pair_id = start + len(pairs)
        return pairs

    def _apply(self, result: RelabelResult) -> None:
        assert self.pref_listener is not None
        batch, counts, totals = result.batch, result.batch.counts, self.totals
        totals.add(batch)
        failed = result.model is None
        totals.failed_rounds += int(failed)
        totals.failed_in_a_row = totals.failed_in_a_row + 1 if failed else 0
        if not failed:
            self.dataset = result.dataset
            self.pref_listener.set_model(result.model)
            totals.refits += 1
            self.last_report = result.report
        self.last_batch = batch
        outcome = (f"no usable label: the predictor is kept (failed round {totals.failed_in_a_row} in a row)"
                   if failed else f"predictor val acc {result.report.val_accuracy:.3f}")
        self.log(f"labels at iteration {result.iteration}: {counts.pairs} pairs, {result.usable} usable, "
                 f"{counts.dropped} dropped (0/1/2/3 = {counts.final}, ties {counts.ties}); "
                 f"{counts.request_errors} failed requests, {counts.failed_prompts} failed prompts, "
                 f"{counts.errors} unreadable replies; dataset {len(self.dataset or [])}; {outcome} "
                 f"(label {result.label_seconds:.1f} s, fit {result.fit_seconds:.1f} s)")
        if batch.budget_hit:
            self.log("LLM budget cap reached: " + "; ".join(batch.notes))
        elif batch.notes and (failed or counts.request_errors or counts.failed_prompts):
            self.log("labelling: " + "; ".join(batch.notes))
        self._write_label_scalars(result)
        if failed and totals.failed_in_a_row >= self.spec.llm.max_failed_rounds:
            why = (f"{totals.failed_in_a_row} labelling rounds in a row gave no usable label "
                   f"({counts.request_errors} failed requests, {counts.failed_prompts} failed prompts in the last)")
            if self.spec.llm.on_failure == "stop":
                raise LabellingFailed(f"{why}; stopping (llm.on_failure = 'stop')")
            self.log(f"warning: {why}; training goes on with the current predictor "
                     "(llm.on_failure = 'stop' would end the run here)")

    def _write_label_scalars(self, result: RelabelResult) -> None:
        if self.writer is None:
            return
        it, w, totals = max(0, result.iteration), self.writer, self.totals
        if result.report is not None:
            w.add_scalar("predictor/val_accuracy", result.report.val_accuracy, it)
            kept = [result.report.members[i] for i in result.report.kept]
            w.add_scalar("predictor/train_loss", float(np.mean([m.train_loss for m in kept])), it)
            w.add_scalar("predictor/val_loss", float(np.mean([m.val_loss for m in kept])), it)
            w.add_scalar("predictor/fit_seconds", result.fit_seconds, it)
        for k, name in enumerate(("label_0", "label_1", "label_2", "label_3")):
            w.add_scalar(f"labels/{name}", totals.labels[k], it)
        for name in ("errors", "ties", "dropped", "request_errors", "failed_prompts", "failed_rounds",
                     "failed_in_a_row", "usable"):
            w.add_scalar(f"labels/{name}", getattr(totals, name), it)
        w.add_scalar("labels/dataset_size", len(self.dataset or []), it)
        w.add_scalar("llm/prompt_tokens", totals.prompt_tokens, it)
        w.add_scalar("llm/completion_tokens", totals.completion_tokens, it)
        if totals.cost is not None:  # an unknown price is not plotted as $0
            w.add_scalar("llm/cost_usd", totals.cost, it)
        if result.batch.agreement is not None:
            w.add_scalar("labels/scripted_agreement", result.batch.agreement, it)

    # ------------------------------------------------------------------ relabelling
    def _launch_relabel(self, iteration: int) -> None:
        pairs = self._with_fresh_ids(PairSet.concat(self.pending))
        self.pending = []
        seed = self.spec.sim.seed + 1000 * (iteration + 1)
        if self.spec.preference.background:
            future = self.pool.submit(relabel_and_fit, self.labeller, pairs, self.dataset, self.spec, seed, iteration)
            self.inflight = (future, pairs)
        else:
            self._apply(relabel_and_fit(self.labeller, pairs, self.dataset, self.spec, seed, iteration))

    def _collect_relabel(self, wait: bool = False) -> None:
        if self.inflight is None:
            return
        future, _ = self.inflight
        if wait or future.done():
            self.inflight = None
            self._apply(future.result())

    # ------------------------------------------------------------------ checkpoints
    def save(self) -> Path:
        from lapp_cli.io import atomic_write

        pending = list(self.pending) + ([self.inflight[1]] if self.inflight is not None else [])
        model = self.pref_listener.model if self.pref_listener is not None else None

        def fill(tmp: Path) -> None:
            self.runner.current_learning_iteration = self.iteration
            self.runner.save(str(tmp / "policy.pt"), infos={"task": self.spec.task.name})
            if model is not None:
                model.save(tmp / "predictor")
            if self.dataset is not None:
                self.dataset.save(tmp / "dataset.npz")
            if pending:
                PairSet.concat(pending).save(tmp / "pending.npz")
            state = {"torch_rng": torch.get_rng_state(), "numpy_rng": self.rng.bit_generator.state,
                     "python_rng": random.getstate(), "totals": self.totals.__dict__,
                     "next_pair_id": self._next_pair_id, "inflight": self.inflight is not None}
            atomic_write(tmp / "trainer.pt", lambda fh: torch.save(state, fh))

        t = self.totals
        meta = {"task": self.spec.task.name, "env_steps": t.env_steps, "refits": t.refits, "labels": t.labels,
                "labels_usable": t.usable, "pairs_labelled": t.pairs_labelled, "dropped": t.dropped,
                "request_errors": t.request_errors, "failed_prompts": t.failed_prompts,
                "unreadable_replies": t.errors, "failed_rounds": t.failed_rounds,
                "failed_rounds_in_a_row": t.failed_in_a_row,
                "cost_usd": t.cost, "cost_known": t.cost_known,  # null, never 0, when a price is unknown
                "preference": self.pref_enabled, "saved_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "labeller": self.spec.llm.labeller if self.pref_enabled else None}
        return self.run.write_checkpoint(self.iteration + 1, fill, meta)  # named by iterations completed

    def restore(self, checkpoint: Path) -> None:
        """Load everything a checkpoint holds; the next iteration continues after it.

        Every file is read as data only (no unpickling of objects): a damaged or crafted file is a
        SpecError naming it, and nothing is written before all of them have been read."""
        from lapp_cli.io import load_tensors
        from lapp_cli.predictor import PreferenceReward

        meta = read_meta(checkpoint)
        load_runner_state(self.runner, checkpoint / "policy.pt")
        self.iteration = int(meta["iteration"]) - 1
        self._restore_trainer_state(load_tensors(checkpoint / "trainer.pt", "trainer state"),
                                    checkpoint / "trainer.pt")
        if (checkpoint / "dataset.npz").is_file():
            self.dataset = _read_pairs(checkpoint / "dataset.npz")
        if (checkpoint / "pending.npz").is_file():
            self.pending = [_read_pairs(checkpoint / "pending.npz")]
        if self.pref_listener is not None and (checkpoint / "predictor").is_dir():
            self.pref_listener.set_model(PreferenceReward.load(checkpoint / "predictor"))

    def _restore_trainer_state(self, state: dict, path: Path) -> None:
        try:
            torch.set_rng_state(state["torch_rng"])
            self.rng.bit_generator.state = state["numpy_rng"]
            random.setstate(state["python_rng"])
            if not isinstance(state["totals"], Mapping):
                raise TypeError("totals is not a dictionary")
            self.totals = Totals.from_state(state["totals"])
            self._next_pair_id = int(state["next_pair_id"])
            self._relabel_on_resume = bool(state["inflight"])
        except KeyError as exc:
            raise SpecError(path, None, f"damaged trainer state: no {str(exc.args[0])[:40]!r}") from None
        except (TypeError, ValueError, RuntimeError, OverflowError) as exc:
            raise SpecError(path, None, f"damaged trainer state ({type(exc).__name__}: {str(exc)[:80]})") from None

    # ------------------------------------------------------------------ the loop
    def train(self, resume_from: Path | None = None) -> Path:
        spec = self.spec
        total = spec.train.iterations
        if resume_from is not None:
            try:
                self.restore(resume_from)
            except BaseException:
                self.env.close()
                raise
            self.log(f"resumed from {resume_from}: {self.iteration + 1} iterations done, continuing at iteration "
                     f"{self.iteration + 2}")
        self._make_labeller()
        self._open_writer()
        stop = _StopFlag()
        failure: LabellingFailed | None = None
        try:
            try:
                if self.pref_enabled and self.pref_listener is not None and self.pref_listener.model is None:
                    self.initial_dataset()
                if self._relabel_on_resume and self.pending:
                    self._launch_relabel(self.iteration)  # the job a kill interrupted; cached labels cost nothing
                while self.iteration + 1 < total and not stop.requested:
                    self._one_iteration(self.iteration + 1)
                    if (self.iteration + 1) % spec.train.save_interval == 0:
                        self.save()
                self._collect_relabel(wait=True)
            except KeyboardInterrupt:
                self.log("interrupted: writing a checkpoint (an unfinished relabel job's pairs stay pending)")
                stop.requested = True
            except LabellingFailed as exc:
                failure = exc
            finally:
                stop.restore()
            path = self.save()
        finally:  # also on errors: no thread, event file or simulator is left open
            self.pool.shutdown(wait=False, cancel_futures=True)
            if self.writer is not None:
                self.writer.close()
            self.env.close()
        if stop.requested:
            raise KeyboardInterrupt
        if failure is not None:
            failure.checkpoint = path
            raise failure
        return path

    def _one_iteration(self, it: int) -> None:
        spec, alg = self.spec, self.runner.alg
        steps = spec.ppo.num_steps_per_env
        self._collect_relabel()
        t0 = time.perf_counter()
        env_seconds, env_rewards, pref_rewards, logs = 0.0, [], [], []
        physics0 = self.env.physics_seconds
        pref0 = self.pref_listener.seconds if self.pref_listener is not None else 0.0
        obs = self.vecenv.get_observations()
        alg.train_mode()
        with torch.inference_mode():
            for _ in range(steps):
                actions = alg.act(obs)
                t_env = time.perf_counter()
                obs, rewards, dones, extras = self.vecenv.step(actions)
                env_seconds += time.perf_counter() - t_env
                alg.process_env_step(obs, rewards, dones, extras)
                env_rewards.append(self.vecenv.last_env_reward.mean().item())
                pref_rewards.append(self.vecenv.last_pref_reward)
                logs.append(extras["log"])
            alg.compute_returns(obs)
        t1 = time.perf_counter()
        losses = alg.update()
        t2 = time.perf_counter()
        self.iteration = it
        self.totals.env_steps += steps * self.env.num_envs
        if self.pref_enabled and self.buffer is not None:
            self.buffer.end_iteration(it)
            pairs = self.buffer.sample_pairs(spec.preference.pairs_per_iteration, source=spec.preference.sampling,
                                             iteration=it)
            if len(pairs):
                self.pending.append(pairs)
            if (it + 1) % spec.preference.relabel_interval == 0 and self.pending:
                if self.inflight is not None:  # the previous job is still running: wait, never queue two
                    self._collect_relabel(wait=True)
                self._launch_relabel(it)
        pref = torch.stack(pref_rewards) if pref_rewards else torch.zeros(1)
        info = {
            "iteration": it, "total": spec.train.iterations, "env_reward": float(np.mean(env_rewards)),
            "pref_reward": float(pref.mean()), "pref_reward_std": float(pref.std()) if pref.numel() > 1 else 0.0,
            "steps_per_s": steps * self.env.num_envs / (t2 - t0), "collect_s": t1 - t0, "update_s": t2 - t1,
            "env_s": env_seconds, "physics_s": self.env.physics_seconds - physics0,
            "pref_inference_s": (self.pref_listener.seconds - pref0) if self.pref_listener is not None else 0.0,
            "labels": self.totals.usable, "dropped": self.totals.dropped,
            "request_errors": self.totals.request_errors, "failed_prompts": self.totals.failed_prompts,
            "failed_in_a_row": self.totals.failed_in_a_row,
            "cost_usd": self.totals.cost_usd, "cost_known": self.totals.cost_known, "refits": self.totals.refits,
            "relabel_running": self.inflight is not None,
            "next_relabel": (spec.preference.relabel_interval - (it + 1) % spec.preference.relabel_interval)
            if self.pref_enabled else None,
            "losses": losses,
        }
        self._write_scalars(it, info, logs)
        if self.on_iteration is not None:
            self.on_iteration(info)

    def _write_scalars(self, it: int, info: dict[str, Any], logs: list[dict[str, Any]]) -> None:
        if self.writer is None:
            return
        w = self.writer
        w.add_scalar("reward/env_step_mean", info["env_reward"], it)
        if self.pref_enabled:
            w.add_scalar("reward/pref_step_mean", info["pref_reward"], it)
            w.add_scalar("reward/pref_step_std", info["pref_reward_std"], it)
        w.add_scalar("perf/steps_per_s", info["steps_per_s"], it)
        w.add_scalar("perf/collect_s", info["collect_s"], it)
        w.add_scalar("perf/update_s", info["update_s"], it)
        w.add_scalar("perf/env_s", info["env_s"], it)
        w.add_scalar("perf/physics_s", info["physics_s"], it)
        w.add_scalar("perf/pref_inference_s", info["pref_inference_s"], it)
        for name, value in info["losses"].items():
            w.add_scalar(f"ppo/{name}", float(value), it)
        merged: dict[str, list[float]] = {}
        for entry in logs:
            for key, value in entry.items():
                if key.startswith(("/reward/", "/episode/", "/sim/")) and "step_mean" not in key:
                    merged.setdefault(key, []).append(float(value))
        for key, values in merged.items():
            w.add_scalar(key.lstrip("/"), float(np.mean(values)), it)


def _read_pairs(path: Path) -> PairSet:
    """A checkpoint's pairs file; a damaged one is a SpecError naming it."""
    try:
        return PairSet.load(path)
    except (ValueError, OSError, EOFError, KeyError, IndexError, TypeError, zipfile.BadZipFile) as exc:
        message = str(exc).removeprefix(f"{path}: ").splitlines()[0] if str(exc) else type(exc).__name__
        raise SpecError(path, None, f"cannot read the pairs file: {message[:200]}") from None


class _StopFlag:
    """SIGTERM behaves like Ctrl-C: finish cleanly with a checkpoint (e.g. a preempted cluster job)."""

    def __init__(self) -> None:
        self.requested = False
        self._previous = signal.getsignal(signal.SIGTERM)
        try:
            signal.signal(signal.SIGTERM, self._handle)
        except ValueError:  # not the main thread
            self._previous = None

    def _handle(self, signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    def restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)
