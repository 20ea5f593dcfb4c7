"""A trained policy from a run checkpoint, on fresh evaluation envs of the run's own task.

The env and the rsl_rl runner are rebuilt from the run's ``spec.toml`` exactly as the trainer built them
(same observation, same network config), then the weights and normalisation are loaded from
``policy.pt`` as tensors only (``load_runner_state``: never rsl_rl's unpickling ``runner.load``).
The inference policy outputs the mean action (no sampling).
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lapp_cli.env import TaskEnv
from lapp_cli.spec.models import RandomizationSpec, TaskSpec
from lapp_cli.training.ppo_config import rsl_rl_config
from lapp_cli.training.rundir import RunDir, load_runner_state, read_meta
from lapp_cli.validate import load_task

if TYPE_CHECKING:
    from lapp_cli.env import TaskEnv


def default_command(spec: TaskSpec) -> float:
    """The paper's evaluation command: 1.0 m/s on stairs, 1.5 m/s on every other terrain."""
    return 1.0 if spec.sim.terrain.type == "stairs" else 1.5


def eval_spec(spec: TaskSpec, num_envs: int, command: float | None = None, randomize: bool = False) -> TaskSpec:
    """The run's spec for evaluation: ``num_envs`` envs, one fixed forward command, no domain randomisation
    (unless ``randomize``), CPU.  The initial-state spread of ``sim.init`` stays: it is the task's."""
    spec = spec.model_copy(deep=True)
    sim = spec.sim
    sim.num_envs = num_envs
    if sim.commands.enabled:
        c = default_command(spec) if command is None else float(command)
        sim.commands = sim.commands.model_copy(update={"lin_vel_x": (c, c), "lin_vel_y": (0.0, 0.0),
                                                       "ang_vel_yaw": (0.0, 0.0)})
    if not randomize:
        sim.randomization = RandomizationSpec()
    spec.train.device = "cpu"
    return spec


def run_spec(run: RunDir, overrides: Sequence[str] = ()) -> TaskSpec:
    return load_task(run.spec_file, list(overrides), from_run=True)


@dataclass
class LoadedPolicy:
    run: RunDir
    checkpoint: Path
    iteration: int
    spec: TaskSpec  # the evaluation spec the env was built from
    trained: TaskSpec  # the run's own spec (training command ranges, randomisation)
    env: TaskEnv
    vecenv: Any  # LappVecEnv
    runner: Any  # rsl_rl OnPolicyRunner
    policy: Any  # rsl_rl MLPModel in eval mode: policy(obs TensorDict) -> mean action

    def close(self) -> None:
        self.env.close()

    def __enter__(self) -> LoadedPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def load_policy(run: RunDir, checkpoint: str | int = "latest", *, num_envs: int = 1, command: float | None = None,
                randomize: bool = False, overrides: Sequence[str] = (), spec: TaskSpec | None = None
                ) -> LoadedPolicy:
    """Rebuild env and runner from the run's spec and load ``checkpoint`` into them."""
    import torch
    from rsl_rl.runners import OnPolicyRunner

    from lapp_cli.training.vecenv import LappVecEnv  # why: torch loads once a run is found (errors come fast)

    path = run.checkpoint(checkpoint)
    meta = read_meta(path)
    base = spec if spec is not None else run_spec(run, overrides)
    espec = eval_spec(base, num_envs, command, randomize)
    torch.set_num_threads(1)  # a rollout only, as in training: MuJoCo's threads have the cores
    env = TaskEnv(espec, obs_noise=False)
    try:
        vecenv = LappVecEnv(env, None, device="cpu")
        with contextlib.redirect_stdout(io.StringIO()):  # rsl_rl prints the networks; stdout stays ours
            runner = OnPolicyRunner(vecenv, rsl_rl_config(espec.ppo), log_dir=None,
                                    device="cpu")
        load_runner_state(runner, path / "policy.pt", {"actor": True, "critic": False, "optimizer": False,
                                                       "iteration": True, "rnd": False})
        policy = runner.get_inference_policy("cpu")
    except BaseException:
        env.close()
        raise
    return LoadedPolicy(run, path, int(meta["iteration"]), espec, base, env, vecenv, runner, policy)
