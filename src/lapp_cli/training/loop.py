"""The LAPP loop (paper Algorithm 2) as one readable path, over rsl_rl's PPO.

    initial rollout -> label initial pairs -> fit predictor          (PreferenceSchedule.start)
    for each iteration:
        swap in a predictor a finished background job fitted         (hook 1: before_iteration)
        rollout num_steps_per_env steps, r = r_E + beta * r_p      (rsl_rl PPO: act / process_env_step)
        PPO update                                                (rsl_rl PPO: compute_returns / update)
        capture pairs_per_iteration pairs from this iteration's segments into the pending buffer;
        every relabel_interval iterations: label pending pairs, FIFO into the dataset, refit, swap predictor
                                                                  (hook 2: after_iteration)
        log every scalar of the iteration                         (RunLogger)
        every save_interval iterations: checkpoint                (Checkpointer)

Labelling and refitting run in a background thread by default (``preference.background``): PPO goes on
with the current predictor and the new one is swapped in at the first iteration boundary after the job
finishes.  With ``background = false`` the job runs inline, which makes runs reproducible step for step.

The preference side lives in ``schedule.py``, the TensorBoard scalars in ``logger.py``, save and restore in
``checkpoint.py``; this module builds the env and the PPO runner and runs the iterations.
"""

from __future__ import annotations

import contextlib
import io
import random
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lapp_cli.env import TaskEnv, task_reads
from lapp_cli.io import available_cores
from lapp_cli.segments import buffer_for
from lapp_cli.spec.models import TaskSpec
from lapp_cli.training.checkpoint import Checkpointer
from lapp_cli.training.init_from import check_fits, find_source, load_initial_weights
from lapp_cli.training.logger import RunLogger, mean_env_logs
from lapp_cli.training.ppo_config import rsl_rl_config
from lapp_cli.training.preference import PreferenceListener, SegmentListener
from lapp_cli.training.rundir import RunDir
from lapp_cli.training.schedule import LabellingFailed, PreferenceSchedule, RoundProgress, TrainingError
from lapp_cli.training.vecenv import LappVecEnv

__all__ = ["LabellingFailed", "Trainer", "TrainingError"]


class Trainer:
    """Owns the env, the PPO runner, the preference schedule, the run logger and the checkpointer of one run."""

    def __init__(self, spec: TaskSpec, run: RunDir, on_iteration: Callable[[dict[str, Any]], None] | None = None,
                 log: Callable[[str], None] = print, progress: RoundProgress | None = None) -> None:
        from rsl_rl.runners import OnPolicyRunner

        # at most one thread per core this process may use: more OpenMP threads than cores spin against each other
        self.update_threads = min(spec.train.torch_threads, available_cores())
        torch.set_num_threads(self.update_threads)
        self.spec, self.run, self.log = spec, run, log
        self.on_iteration = on_iteration
        torch.manual_seed(spec.sim.seed)
        random.seed(spec.sim.seed)
        self.device = spec.train.device
        # on the backend's device (the VecEnv moves tensors to the PPO device), keeping only what the task reads
        self.env = TaskEnv(spec, reads=task_reads(spec))
        self.pref_enabled = spec.preference.enabled
        self.pref_listener: PreferenceListener | None = None
        self.buffer = None
        if self.pref_enabled:
            self.buffer = buffer_for(spec, self.env.num_envs)
            self.env.listeners.append(SegmentListener(self.buffer))
            self.pref_listener = PreferenceListener(self.env.num_envs, spec.preference.beta)
            self.env.listeners.append(self.pref_listener)
        self.vecenv = LappVecEnv(self.env, self.pref_listener, device=self.device)
        with contextlib.redirect_stdout(io.StringIO()):  # rsl_rl prints both networks; we keep stdout ours
            self.runner = OnPolicyRunner(self.vecenv, rsl_rl_config(spec.ppo), log_dir=None, device=self.device)
        self.schedule = PreferenceSchedule(spec, self.buffer, self.pref_listener, log, progress)
        self.logger = RunLogger(run.events, spec)
        self.checkpointer = Checkpointer(spec, run)
        self.iteration = -1  # last completed PPO iteration
        # (when the current iteration's span began, the schedule's waited seconds then): the ETA's timings
        self._span = (time.perf_counter(), 0.0)

    # what the schedule keeps, under the names callers know
    totals = property(lambda self: self.schedule.totals)
    dataset = property(lambda self: self.schedule.dataset)
    labeller = property(lambda self: self.schedule.labeller)
    last_batch = property(lambda self: self.schedule.last_batch)
    last_report = property(lambda self: self.schedule.last_report)

    def save(self) -> Path:
        return self.checkpointer.save(self.iteration, self.runner, self.schedule)

    def restore(self, checkpoint: Path) -> None:
        """Load everything a checkpoint holds; the next iteration continues after it."""
        self.iteration = self.checkpointer.restore(checkpoint, self.runner, self.schedule)

    def init_from_source(self) -> None:
        """A new run's policy from another run's checkpoint (train.init_from); everything else starts fresh."""
        try:
            source = find_source(str(self.spec.train.init_from), root=self.spec.train.run_dir)
            check_fits(source, self.spec)
            load_initial_weights(self.runner, source, self.spec.train.init_critic)
        except BaseException:
            self.env.close()
            raise
        parts = "actor and critic" if self.spec.train.init_critic else "actor (a fresh critic)"
        self.log(f"initialised the {parts} from {source.recorded}; starting at iteration 1")

    # ------------------------------------------------------------------ the loop
    def train(self, resume_from: Path | None = None) -> Path:
        spec, schedule = self.spec, self.schedule
        if resume_from is not None:
            try:
                self.restore(resume_from)
            except BaseException:
                self.env.close()
                raise
            self.log(f"resumed from {resume_from}: {self.iteration + 1} iterations done, continuing at iteration "
                     f"{self.iteration + 2}")
        elif spec.train.init_from is not None:
            self.init_from_source()
        if resume_from is not None or spec.train.init_from is not None:
            # a policy that already walks would time every env out on one step, every episode, from here
            self.env.stagger_episodes(seed=spec.sim.seed + self.iteration + 1)
        schedule.make_labeller()
        stop = _StopFlag()
        failure: LabellingFailed | None = None
        try:
            try:
                self.logger.open()  # in here: a W&B run that does not start still closes the env
                schedule.start(self.vecenv, self.runner.alg.get_policy(), self.iteration)
                self._span = (time.perf_counter(), schedule.waited)  # setup and the initial round are not iterations
                while self.iteration + 1 < spec.train.iterations and not stop.requested:
                    self._one_iteration(self.iteration + 1)
                    if (self.iteration + 1) % spec.train.save_interval == 0:
                        self.save()
                schedule.finish()
            except KeyboardInterrupt:
                self.log("interrupted: writing a checkpoint (an unfinished relabel job's pairs stay pending)")
                stop.requested = True
            except LabellingFailed as exc:
                failure = exc
            finally:
                stop.restore()
            path = self.save()
        finally:  # also on errors: no thread, event file or simulator is left open
            schedule.close()
            self.logger.log({"rounds": schedule.take_rounds()})  # the initial labels, a job collected last
            self.logger.close()
            self.env.close()
        if stop.requested:
            raise KeyboardInterrupt
        if failure is not None:
            failure.checkpoint = path
            raise failure
        return path

    def _one_iteration(self, it: int) -> None:
        from rsl_rl.utils import check_nan

        spec, alg, schedule = self.spec, self.runner.alg, self.schedule
        steps = spec.ppo.num_steps_per_env
        schedule.before_iteration()
        t0 = time.perf_counter()
        env_seconds, env_rewards, pref_rewards, logs = 0.0, [], [], []
        physics0 = self.env.physics_seconds
        pref0 = self.pref_listener.seconds if self.pref_listener is not None else 0.0
        torch.set_num_threads(1)  # the rollout's tensors are small; MuJoCo's threads have the cores
        obs = self.vecenv.get_observations()
        alg.train_mode()
        with torch.inference_mode():
            for _ in range(steps):
                actions = alg.act(obs)
                t_env = time.perf_counter()
                obs, rewards, dones, extras = self.vecenv.step(actions)
                env_seconds += time.perf_counter() - t_env
                try:
                    check_nan(obs, rewards, dones)
                except ValueError as exc:
                    raise TrainingError(f"iteration {it + 1}: {exc}") from None
                alg.process_env_step(obs, rewards, dones, extras)
                env_rewards.append(self.vecenv.last_env_reward.mean().item())
                pref_rewards.append(self.vecenv.last_pref_reward)
                logs.append(extras["log"])
            alg.compute_returns(obs)
        t1 = time.perf_counter()
        torch.set_num_threads(self.update_threads)  # the physics threads are idle during the update
        losses = alg.update()
        t2 = time.perf_counter()
        self.iteration = it
        schedule.totals.env_steps += steps * self.env.num_envs
        schedule.after_iteration(it)
        # an iteration's span runs from the end of the one before: the checkpoint written in between counts
        (began, waited), now = self._span, time.perf_counter()
        self._span = (now, schedule.waited)
        pref = torch.stack(pref_rewards) if pref_rewards else torch.zeros(1)
        t = schedule.totals
        info = {
            "iteration": it, "total": spec.train.iterations, "preference": self.pref_enabled,
            "env_reward": float(np.mean(env_rewards)),
            "pref_reward": float(pref.mean()), "pref_reward_std": float(pref.std()) if pref.numel() > 1 else 0.0,
            "steps_per_s": steps * self.env.num_envs / (t2 - t0), "collect_s": t1 - t0, "update_s": t2 - t1,
            "env_s": env_seconds, "physics_s": self.env.physics_seconds - physics0,
            "pref_inference_s": (self.pref_listener.seconds - pref0) if self.pref_listener is not None else 0.0,
            "labels": t.usable, "dropped": t.dropped, "request_errors": t.request_errors,
            "failed_prompts": t.failed_prompts, "failed_in_a_row": t.failed_in_a_row,
            "cost_usd": t.cost_usd, "cost_known": t.cost_known, "refits": t.refits,
            "relabel_running": schedule.inflight is not None, "next_relabel": schedule.next_relabel(it),
            "losses": losses, "env_log": mean_env_logs(logs), "rounds": schedule.take_rounds(),
            "iteration_s": now - began, "relabel_wait_s": schedule.waited - waited,
            "relabel_eta_s": schedule.expected_wait(it),
        }
        self.logger.log(info)
        if self.on_iteration is not None:
            self.on_iteration(info)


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
