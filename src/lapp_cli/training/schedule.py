"""The preference schedule of the LAPP loop (paper Algorithm 2, the part beside PPO).

Pairs captured each iteration wait in ``pending``; every ``relabel_interval`` iterations they are labelled,
pushed into the FIFO dataset and a fresh predictor is fitted (``launch``).  With ``preference.background``
that job runs in a worker thread (``inflight``) and its result is swapped in at the next iteration boundary
(``collect``); otherwise it runs inline.  ``apply`` books a result: counters, predictor swap, the round's
scalars for the run logger, and the ``llm.on_failure`` rule for rounds without a usable label.

A round's ``iteration`` is the 0-based index of the iteration it followed; the initial round is stored as -1
(pair files, round scalars).  What the user reads is 1-based and names the initial round (``stage_title``).
A ``RoundProgress`` (the live display) shows each labelling and each fit while it runs.

Pair ids come from one counter, the segment buffer's: a pair keeps the id it was sampled with (the label
cache, the replay labeller and resume key on it), and checkpoints carry the counter on.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from collections.abc import Callable, Mapping
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch

from lapp_cli.labels import LabelContext, make_labeller
from lapp_cli.pairs import PairSet
from lapp_cli.predictor import fit_pairs
from lapp_cli.predictor.queries import QueryPlan, select_queries
from lapp_cli.spec.models import TaskSpec
from lapp_cli.state import schema_for

if TYPE_CHECKING:
    from lapp_cli.predictor.fitting import EpochCallback
    from lapp_cli.segments import SegmentBuffer
    from lapp_cli.training.preference import PreferenceListener
    from lapp_cli.training.vecenv import LappVecEnv


class TrainingError(RuntimeError):
    """A run cannot go on (e.g. no usable labels); the CLI prints it in one line and exits 1."""


class LabellingFailed(TrainingError):
    """``llm.on_failure = "stop"``: too many relabel rounds in a row without a usable label.  The trainer
    writes a checkpoint first; ``checkpoint`` is where."""

    checkpoint: Path | None = None


class RoundProgress(Protocol):
    """Where a round shows its stages while they run (``TrainDisplay``).  Each stage is a context manager that
    yields the callback to report to; ``foreground``: the loop waits for it (else a background job calls from
    its worker thread)."""

    def labelling(self, title: str, pairs: int, foreground: bool
                  ) -> AbstractContextManager[Callable[[int, int], None]]: ...

    def fitting(self, title: str, members: int, max_epochs: int, foreground: bool
                ) -> AbstractContextManager[EpochCallback]: ...


_TITLES = {"labels": ("initial labels", "labels after iteration {}"),
           "fit": ("initial fit", "refit after iteration {}"),
           "round": ("initial round", "relabel after iteration {}")}


def stage_title(iteration: int, stage: str) -> str:
    """What the user reads for ``stage`` ("labels", "fit", "round") of the round after 0-based ``iteration``:
    the stored -1 is the initial round."""
    initial, later = _TITLES[stage]
    return initial if iteration < 0 else later.format(iteration + 1)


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
                    iteration: int, progress: RoundProgress | None = None, foreground: bool = True) -> RelabelResult:
    """Label ``pairs``, push them into the FIFO dataset, fit a fresh ensemble. Runs in a worker thread."""
    start = time.perf_counter()
    watch = (nullcontext(None) if progress is None else
             progress.labelling(stage_title(iteration, "labels"), len(pairs), foreground))
    with watch as report:
        batch = labeller.label(pairs, LabelContext(iteration=iteration, progress=report))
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
    pref = spec.preference
    watch = (nullcontext(None) if progress is None else
             progress.fitting(stage_title(iteration, "fit"), pref.ensemble_size, pref.n_max, foreground))
    with watch as on_epoch:
        model, report = fit_pairs(new_dataset, pref, spec.state, spec.observation, schema_for(spec.sim.robot),
                                  seed=seed, on_epoch=on_epoch)
    return RelabelResult(iteration, labelled, new_dataset, model, report, batch, mid - start,
                         time.perf_counter() - mid)


class PreferenceSchedule:
    """Pending pairs, the in-flight relabel job, the FIFO dataset and the run's counters.

    ``buffer`` and ``listener`` are None for a PPO baseline (``preference.enabled = false``): the hooks then do
    nothing and only ``totals.env_steps`` counts."""

    def __init__(self, spec: TaskSpec, buffer: SegmentBuffer | None, listener: PreferenceListener | None,
                 log: Callable[[str], None] = print, progress: RoundProgress | None = None) -> None:
        self.spec, self.buffer, self.listener, self.log, self.progress = spec, buffer, listener, log, progress
        self.enabled = buffer is not None and listener is not None
        self.labeller: Any = None
        self.dataset: PairSet | None = None
        self.pending: list[PairSet] = []
        self.inflight: tuple[concurrent.futures.Future[RelabelResult], PairSet] | None = None
        self.totals = Totals()
        self.queries = QueryPlan()
        self.last_report: Any = None
        self.last_batch: Any = None
        self.rounds: list[dict[str, Any]] = []  # applied rounds the run logger has not taken yet
        self.relabel_on_resume = False  # a checkpoint was written while a relabel job was running
        self._reid_pending = False  # an older checkpoint: its pending pairs get ids from its counter
        # what the ETA needs: seconds the loop waited for rounds (inline rounds, background jobs it waited for)
        self.waited = 0.0
        self._background_waits, self._collected = 0.0, 0
        self._label_rate = self._fit_rate = 0.0  # seconds per labelled pair, per dataset pair of a fit
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="lapp-relabel")

    # ------------------------------------------------------------------ the hooks of the loop
    def start(self, vecenv: LappVecEnv, policy: Callable[..., torch.Tensor], iteration: int) -> None:
        """Before the first iteration: the labeller, the initial dataset when there is no predictor yet, and
        the relabel job a kill interrupted (cached labels cost nothing)."""
        if not self.enabled:
            return
        self.make_labeller()
        assert self.listener is not None
        if self.listener.model is None:
            self._initial_dataset(vecenv, policy)
        if self.relabel_on_resume and self.pending:
            self.launch(iteration)

    def make_labeller(self) -> None:
        """The labeller, told what a resumed run has spent (its budget cap counts it)."""
        if self.enabled and self.labeller is None:
            self.labeller = make_labeller(self.spec, spent_usd=self.totals.cost_usd)

    def before_iteration(self) -> None:
        """Swap in the predictor of a finished background job."""
        self.collect()

    def after_iteration(self, it: int) -> None:
        """Capture this iteration's pairs; every ``relabel_interval`` iterations, label and refit."""
        if not self.enabled:
            return
        assert self.buffer is not None
        pref = self.spec.preference
        self.buffer.end_iteration(it)
        wanted = self.queries.pairs_per_iteration(pref)
        if wanted:
            pairs = self._ask(wanted, it)
            if len(pairs):
                self.pending.append(pairs)
        elif (it + 1) % pref.relabel_interval == 0:
            self._probe(it)
        if (it + 1) % pref.relabel_interval == 0 and self.pending:
            if self.inflight is not None:  # the previous job is still running: wait, never queue two
                self.collect(wait=True)
            self.launch(it)

    def _candidates(self, n: int, it: int) -> PairSet:
        assert self.buffer is not None
        pref = self.spec.preference
        return self.buffer.sample_pairs(n, source=pref.sampling, iteration=it)

    def _ask(self, n: int, it: int) -> PairSet:
        """This iteration's pairs to label: ``n`` of ``queries.candidates`` times as many, chosen by the
        query rule; they take consecutive pair ids (the candidates left out give theirs back)."""
        assert self.buffer is not None and self.listener is not None
        q = self.spec.preference.queries
        if not q.needs_committee:
            return self._candidates(n, it)
        first = self.buffer.next_pair_id
        candidates = self._candidates(n * q.candidates, it)
        model = self.listener.model
        chosen, spread = select_queries(candidates, n, q, None if model is None else model.voters, self.buffer.rng)
        self.queries.observe(spread)
        pairs = candidates.subset(chosen)
        pairs.pair_id = np.arange(first, first + len(pairs), dtype=np.int64)
        self.buffer.next_pair_id = first + len(pairs)
        return pairs

    def _probe(self, it: int) -> None:
        """Not asking (a stable predictor): do the members disagree on the policy's new segments?"""
        assert self.buffer is not None and self.listener is not None
        pref, model = self.spec.preference, self.listener.model
        if model is None:
            return
        first = self.buffer.next_pair_id
        candidates = self._candidates(pref.pairs_per_iteration * pref.queries.candidates, it)
        self.buffer.next_pair_id = first  # nothing is labelled: no pair id is used
        _, spread = select_queries(candidates, 0, pref.queries, model.voters, self.buffer.rng)
        if self.queries.probe(pref.queries, spread):
            self.log(f"queries: the ensemble disagrees again (spread {spread:.3f}) after iteration {it + 1}: "
                     f"asking for {self.queries.pairs_per_iteration(pref)} pairs per iteration")

    def finish(self) -> None:
        """After the last iteration: wait for a running job."""
        self.collect(wait=True)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    def next_relabel(self, it: int) -> int | None:
        """Iterations until the next relabel round, after iteration ``it``."""
        interval = self.spec.preference.relabel_interval
        return interval - (it + 1) % interval if self.enabled else None

    def expected_wait(self, it: int) -> float:
        """Seconds the loop will still wait for relabel rounds after iteration ``it``, for the ETA.  An inline
        round makes PPO wait while it labels and fits: the last round's seconds per pair, at the current pairs
        per iteration and the growing dataset; a background job costs what the loop waited for the jobs so far."""
        if not self.enabled:
            return 0.0
        pref = self.spec.preference
        new = pref.relabel_interval * self.queries.pairs_per_iteration(pref)
        rounds = self.spec.train.iterations // pref.relabel_interval - (it + 1) // pref.relabel_interval
        if new == 0 or rounds <= 0:
            return 0.0
        if pref.background:
            return rounds * self._background_waits / self._collected if self._collected else 0.0
        size, total = len(self.dataset or []), 0.0
        for _ in range(rounds):
            size = min(pref.dataset_size, size + new)
            total += self._label_rate * new + self._fit_rate * size
        return total

    def take_rounds(self) -> list[dict[str, Any]]:
        rounds, self.rounds = self.rounds, []
        return rounds

    # ------------------------------------------------------------------ relabel jobs
    def _initial_dataset(self, vecenv: LappVecEnv, policy: Callable[..., torch.Tensor]) -> None:
        """Roll out the initial policy, sample and label the initial pairs, fit the first predictor."""
        assert self.buffer is not None
        pref, steps, num_envs = self.spec.preference, self.spec.prompt.segment_length, vecenv.num_envs
        obs = vecenv.get_observations()
        wanted, gathered, rollout = pref.initial_pairs, [], 0
        self.log(f"initial rollout: gathering {wanted} segment pairs with the initial policy")
        while sum(len(p) for p in gathered) < wanted:
            with torch.inference_mode():
                for _ in range(steps):
                    obs, _, _, _ = vecenv.step(policy(obs, stochastic_output=True))
            rollout += 1
            available = self.buffer.end_iteration(-rollout)
            take = min(wanted - sum(len(p) for p in gathered), available // 2)
            if take > 0:
                gathered.append(self.buffer.sample_pairs(take, source="latest", iteration=-rollout))
            if rollout > 50 * max(1, wanted // max(1, num_envs)):
                raise TrainingError("the initial rollout produced too few segments; raise num_envs or lower "
                                    "preference.initial_pairs")
        self.totals.env_steps += rollout * steps * num_envs
        self.apply(relabel_and_fit(self.labeller, PairSet.concat(gathered), None, self.spec, self.spec.sim.seed,
                                   -1, self.progress))

    def launch(self, iteration: int) -> None:
        pairs = PairSet.concat(self.pending)
        self.pending = []
        seed = self.spec.sim.seed + 1000 * (iteration + 1)
        if self.spec.preference.background:
            future = self._pool.submit(relabel_and_fit, self.labeller, pairs, self.dataset, self.spec, seed,
                                       iteration, self.progress, False)
            self.inflight = (future, pairs)
        else:
            started = time.perf_counter()
            try:
                self.apply(relabel_and_fit(self.labeller, pairs, self.dataset, self.spec, seed, iteration,
                                           self.progress))
            finally:
                self.waited += time.perf_counter() - started

    def collect(self, wait: bool = False) -> None:
        if self.inflight is None:
            return
        future, _ = self.inflight
        if wait or future.done():
            self.inflight = None
            started = time.perf_counter()
            try:
                result = future.result()
            finally:
                waited = time.perf_counter() - started
                self.waited += waited
                self._background_waits += waited
                self._collected += 1
            self.apply(result)

    def apply(self, result: RelabelResult) -> None:
        assert self.listener is not None
        batch, counts, totals = result.batch, result.batch.counts, self.totals
        totals.add(batch)
        failed = result.model is None
        totals.failed_rounds += int(failed)
        totals.failed_in_a_row = totals.failed_in_a_row + 1 if failed else 0
        query_spread = self.queries.disagreement
        if len(result.labelled):
            self._label_rate = result.label_seconds / len(result.labelled)
        if not failed:
            self._fit_rate = result.fit_seconds / max(1, len(result.dataset))
            self.dataset = result.dataset
            self.listener.set_model(result.model)
            totals.refits += 1
            self.last_report = result.report
            if result.iteration >= 0:  # the initial set is not a round of the schedule
                self._end_query_round(result.report.val_accuracy)
        self.last_batch = batch
        outcome = (f"no usable label: the predictor is kept (failed round {totals.failed_in_a_row} in a row)"
                   if failed else f"predictor val acc {result.report.val_accuracy:.3f}"
                   + ("" if self.spec.preference.reward_offset == "fit" else
                      f", r_p shifted by {-result.model.offset:+.4f} ({self.spec.preference.reward_offset})"))
        self.log(f"{stage_title(result.iteration, 'round')}: {counts.pairs} pairs, {result.usable} usable, "
                 f"{counts.dropped} dropped (0/1/2/3 = {counts.final}, ties {counts.ties}); "
                 f"{counts.request_errors} failed requests, {counts.failed_prompts} failed prompts, "
                 f"{counts.errors} unreadable replies; dataset {len(self.dataset or [])}; {outcome} "
                 f"(label {result.label_seconds:.1f} s, fit {result.fit_seconds:.1f} s)")
        if batch.budget_hit:
            self.log("LLM budget cap reached: " + "; ".join(batch.notes))
        elif batch.notes and (failed or counts.request_errors or counts.failed_prompts):
            self.log("labelling: " + "; ".join(batch.notes))
        self.rounds.append({**self._round_info(result), "query_spread": query_spread,
                            "pairs_per_iteration": self.queries.pairs_per_iteration(self.spec.preference)})
        if failed and totals.failed_in_a_row >= self.spec.llm.max_failed_rounds:
            why = (f"{totals.failed_in_a_row} labelling rounds in a row gave no usable label "
                   f"({counts.request_errors} failed requests, {counts.failed_prompts} failed prompts in the last)")
            if self.spec.llm.on_failure == "stop":
                raise LabellingFailed(f"{why}; stopping (llm.on_failure = 'stop')")
            self.log(f"warning: {why}; training goes on with the current predictor "
                     "(llm.on_failure = 'stop' would end the run here)")
        if batch.budget_hit and self.spec.llm.on_budget == "stop":  # booked above: the checkpoint counts the spend
            raise LabellingFailed(f"budget cap llm.max_cost_usd = ${self.spec.llm.max_cost_usd:g} reached; stopping "
                                  "(llm.on_budget = 'stop'): raise llm.max_cost_usd to label on "
                                  "(--resume with --set llm.max_cost_usd=N)")

    def _end_query_round(self, val_accuracy: float) -> None:
        q, was_asking = self.spec.preference.queries, self.queries.asking
        self.queries.end_round(q, val_accuracy)
        if was_asking and not self.queries.asking:
            self.log(f"queries: predictor stable for {self.queries.stable_rounds} rounds (accuracy within "
                     f"{q.stable_accuracy:g}, member spread under {q.stable_disagreement:g}): no more questions "
                     "until the ensemble disagrees again")

    def _round_info(self, result: RelabelResult) -> dict[str, Any]:
        """What the run logger plots of one applied round (the counters as they stand now)."""
        report, t = result.report, self.totals
        info: dict[str, Any] = {"iteration": result.iteration, **dataclasses.asdict(t), "usable": t.usable,
                                "cost": t.cost, "dataset_size": len(self.dataset or []),
                                "agreement": result.batch.agreement, "fit_seconds": result.fit_seconds}
        if report is not None:
            kept = [report.members[i] for i in report.kept]
            info.update(val_accuracy=report.val_accuracy, train_loss=float(np.mean([m.train_loss for m in kept])),
                        val_loss=float(np.mean([m.val_loss for m in kept])))
        if result.model is not None:
            info["reward_offset"] = result.model.offset
        return info

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_parts(self) -> tuple[Any, PairSet | None, PairSet | None, dict[str, Any]]:
        """(predictor, dataset, pending pairs including a running job's, state) for a checkpoint."""
        pending = list(self.pending) + ([self.inflight[1]] if self.inflight is not None else [])
        model = self.listener.model if self.listener is not None else None
        state = {"totals": self.totals.__dict__, "next_pair_id": self.next_pair_id,
                 "inflight": self.inflight is not None, "pair_ids": "sampled", "queries": self.queries.to_state()}
        return model, self.dataset, PairSet.concat(pending) if pending else None, state

    @property
    def next_pair_id(self) -> int:
        return self.buffer.next_pair_id if self.buffer is not None else 0

    def load_state(self, state: Mapping[str, Any]) -> None:
        """A checkpoint's state; KeyError, TypeError or ValueError when it is damaged."""
        if not isinstance(state["totals"], Mapping):
            raise TypeError("totals is not a dictionary")
        totals = Totals.from_state(state["totals"])
        next_pair_id, inflight = int(state["next_pair_id"]), bool(state["inflight"])
        self.totals, self.relabel_on_resume = totals, inflight
        self.queries = QueryPlan.from_state(state["queries"]) if "queries" in state else QueryPlan()
        # before "pair_ids" was recorded the counter was the trainer's, and pending pairs got ids at launch
        self._reid_pending = state.get("pair_ids") != "sampled"
        if self.buffer is not None:
            self.buffer.next_pair_id = next_pair_id

    def load_pairs(self, dataset: PairSet | None, pending: PairSet | None, model: Any) -> None:
        if dataset is not None:
            self.dataset = dataset
        if pending is not None:
            if self._reid_pending and self.buffer is not None:  # the ids its launch would have given them
                start = self.buffer.next_pair_id
                pending.pair_id = np.arange(start, start + len(pending), dtype=np.int64)
                self.buffer.next_pair_id = start + len(pending)
            self.pending = [pending]
        if self.listener is not None and model is not None:
            self.listener.set_model(model)
