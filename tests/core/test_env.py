"""TaskEnv: the device comes from the backend and the step path makes no host copies; contact thresholds
reach the named state; staggered first episodes.

A backend declares where its named state lives (``backend.device``; "cpu" when it says nothing).  The env,
its observation noise, segment capture and the preference listener keep everything on that device; the
only host copy of captured segments is once per iteration (``end_iteration``).  No GPU here: the device is
"cpu", but it reaches the env through the backend's attribute, and the copy count is device-independent
(it counts the conversion calls themselves, which cost a device -> host transfer on a GPU).
"""

from __future__ import annotations

import contextlib
from collections import Counter
from typing import Any

import numpy as np
import pytest
import torch

from lapp_cli.env import TaskEnv, backend_device
from lapp_cli.observations import ObservationBuilder
from lapp_cli.predictor import fit_pairs
from lapp_cli.segments import buffer_for
from lapp_cli.spec.models import PreferenceSpec
from lapp_cli.training.preference import PreferenceListener, SegmentListener
from lapp_cli.training.vecenv import LappVecEnv
from lapp_cli.validate import load_task
from tests.conftest import SMALL, TASKS, HostCopyCounter

pytestmark = pytest.mark.integration


# 4 envs, 8-step windows, 0.3 s episodes (15 steps): rollouts of a few dozen steps end episodes and close windows
# and observation noise on (no task file has any), so the noise generator is drawn every step
DEVICE_SMALL = ["sim.num_envs=4", "prompt.segment_length=8", "sim.episode_length_s=0.3",
                "observation.policy.base_ang_vel.noise=0.2", "observation.policy.joint_pos_rel.noise=0.01"]


class DeclaredDeviceBackend:
    """The task's real backend, declaring ``device`` as an attribute; its own work is not counted (the
    backends are another module's business: this pins the env, capture and listeners)."""

    def __init__(self, inner: Any, device: str, counter: HostCopyCounter | None = None) -> None:
        self._inner, self.device, self._counter = inner, device, counter

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def _quiet(self) -> contextlib.AbstractContextManager:
        return self._counter.pause() if self._counter is not None else contextlib.nullcontext()

    def step(self, actions: torch.Tensor) -> Any:
        assert actions.device == torch.device(self.device)
        with self._quiet():
            return self._inner.step(actions)

    def reset(self, ids: torch.Tensor | None = None) -> None:
        assert ids is None or ids.device == torch.device(self.device)
        with self._quiet():
            self._inner.reset(ids)


def make_env(declared: str = "cpu", counter: HostCopyCounter | None = None, **kwargs: Any) -> TaskEnv:
    from lapp_backends import load_backend_class

    spec = load_task(TASKS / "plane.toml", DEVICE_SMALL)

    def factory(sim: Any, **_: Any) -> DeclaredDeviceBackend:
        return DeclaredDeviceBackend(load_backend_class(sim.backend)(sim), declared, counter)

    return TaskEnv(spec, backend_factory=factory, **kwargs)


def lapp_rig(counter: HostCopyCounter | None = None) -> tuple[LappVecEnv, Any, PreferenceListener]:
    """Env + segment capture + a fitted preference reward + the VecEnv adding beta * r_p, as training wires them."""
    env = make_env(counter=counter)
    buffer = buffer_for(env.spec, env.num_envs)
    env.listeners.append(SegmentListener(buffer))
    listener = PreferenceListener(env.num_envs, beta=0.5)
    env.listeners.append(listener)
    vecenv = LappVecEnv(env, listener)
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):  # one rollout to have segments, then a predictor fitted on random labels
        vecenv.step(torch.randn(env.num_envs, env.num_actions, generator=gen))
    buffer.end_iteration(0)
    pairs = buffer.sample_pairs(6)
    pairs.label[:] = np.random.default_rng(0).random(len(pairs.label)) > 0.5
    pspec = PreferenceSpec(seq_len=4, layers=1, embed_dim=16, heads=2, ensemble_size=2, keep=1, n_min=1, n_max=2)
    listener.set_model(fit_pairs(pairs, pspec, env.spec.state, env.spec.observation, seed=0)[0])
    return vecenv, buffer, listener


def test_the_env_takes_its_device_from_the_backend() -> None:
    assert backend_device(object()) == torch.device("cpu")  # a backend that says nothing: the CPU
    assert backend_device(type("B", (), {"device": "cuda"})()) == torch.device("cuda")
    env = make_env("cpu")
    try:
        assert env.device == torch.device(env.backend.device)
        assert env.episode_length.device == env.device
        assert env.obs_builder.generator.device == env.device
        with pytest.raises(ValueError, match="differs from the backend"):
            make_env("cpu", device="meta")
        make_env("cpu", device="cpu").close()  # agreeing is fine
    finally:
        env.close()


def test_noise_capture_and_preference_run_on_the_declared_device() -> None:
    vecenv, buffer, listener = lapp_rig()
    env = vecenv.env
    try:
        device = torch.device(env.backend.device)
        gen = torch.Generator().manual_seed(1)
        for _ in range(20):
            _obs, reward, _dones, _ = vecenv.step(torch.randn(env.num_envs, env.num_actions, generator=gen))
            assert torch.isfinite(reward).all() and reward.device == device
        assert buffer.device == device and all(r.device == device for r in buffer._ring.values())
        assert listener.device == device and listener.last_reward().device == device
        assert listener._history is not None and listener._history.device == device
        assert buffer.end_iteration(1) > 0
        pairs = buffer.sample_pairs(2)
        assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in pairs.segments.values())
    finally:
        env.close()


def test_observation_noise_draws_are_unchanged_on_the_cpu() -> None:
    """The noise generator is made on the backend's device; on the CPU it is the stream it always was (a
    CPU ``torch.Generator`` seeded with sim.seed + 7)."""
    env = make_env("cpu")
    try:
        reference = ObservationBuilder(env.spec.observation.policy,
                                       torch.Generator().manual_seed(env.spec.sim.seed + 7), schema=env.schema)
        assert reference.has_noise
        torch.testing.assert_close(env.observations()[0], reference(env.state, noise=True), rtol=0, atol=0)
        for _ in range(3):
            torch.testing.assert_close(env.obs_builder(env.state, noise=True), reference(env.state, noise=True),
                                       rtol=0, atol=0)
    finally:
        env.close()


def _rollout_copies(steps: int) -> tuple[Counter[str], Counter[str]]:
    """Host conversions during ``steps`` policy steps, and during the end-of-iteration capture."""
    counter = HostCopyCounter()
    vecenv, buffer, _ = lapp_rig(counter)
    env = vecenv.env
    try:
        actions = torch.randn(steps, env.num_envs, env.num_actions, generator=torch.Generator().manual_seed(2))
        with counter:
            for t in range(steps):
                vecenv.step(actions[t])
        during = counter.calls
        counter = HostCopyCounter()
        with counter:
            buffer.end_iteration(1)
            buffer.sample_pairs(2)
        return during, counter.calls
    finally:
        env.close()


def test_no_host_copy_per_step_and_one_capture_copy_per_iteration() -> None:
    short, short_iter = _rollout_copies(5)
    long, long_iter = _rollout_copies(40)  # episodes end and windows close in both
    assert long == short, f"host conversions grow with the rollout: {dict(short)} after 5 steps, {dict(long)} after 40"
    assert long.total() == 0, dict(long)
    # the once-per-iteration copy: a fixed number of conversions (one per captured variable and batch)
    assert long_iter == short_iter
    assert 0 < long_iter.total() <= 4 * len(buffer_for(load_task(TASKS / "plane.toml", DEVICE_SMALL)).names)


def test_paper_contact_thresholds_reach_the_named_state() -> None:
    from lapp_cli.env import TaskEnv

    for contact in ("norm", "vertical"):
        spec = load_task(TASKS / "plane.toml", ["sim.num_envs=2", f'sim.contact.foot_contact="{contact}"',
                                                "sim.contact.foot_force=1e6"])
        env = TaskEnv(spec, obs_noise=False)
        try:
            env.step(torch.zeros(2, 12))
            assert not env.state["feet_contacts"].any()  # no foot carries 1 MN: the threshold is the spec's
        finally:
            env.close()


def test_a_staggered_env_times_out_each_env_once_at_its_own_step_then_at_the_limit() -> None:
    from lapp_cli.env import TaskEnv

    # no termination: every episode ends at a time-out, so the steps they end at are the stagger alone
    spec = load_task(TASKS / "plane.toml", [*SMALL, "sim.episode_length_s=0.4", "sim.termination.base_contact=false"])
    env = TaskEnv(spec, obs_noise=False)
    limit, still = env.max_episode_length, torch.zeros(env.num_envs, env.num_actions)

    def time_out_steps(steps: int) -> list[list[int]]:
        seen: list[list[int]] = [[] for _ in range(env.num_envs)]
        for k in range(1, steps + 1):
            out = env.step(still)
            assert not out.terminated.any(), "a standing robot fell: the time-outs below mean nothing"
            for i in out.time_outs.nonzero().flatten().tolist():
                seen[i].append(k)
        return seen

    try:
        assert time_out_steps(2 * limit) == [[limit, 2 * limit]] * env.num_envs  # in step, as a resume starts
        env.stagger_episodes(seed=3)
        staggered = time_out_steps(2 * limit)
    finally:
        env.close()
    firsts = [steps[0] for steps in staggered]
    assert all(1 <= f <= limit for f in firsts) and len(set(firsts)) >= env.num_envs // 2
    assert all(steps == [steps[0], steps[0] + limit] for steps in staggered)  # then whole episodes
