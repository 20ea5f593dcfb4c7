"""The full env step vs raw ``mujoco.batch.Batch`` stepping of the same compiled model, side by side.

The raw loop writes random PD targets into ``ctrl`` and calls ``Batch.step(nstep=decimation)`` on a batch
built exactly as the backend builds its own (same model, threads, persistence, end-of-step stage); the
env loop calls ``TaskEnv.step(actions)`` of tasks/plane.toml with random actions of the same spread, so it
pays for physics, the named state, the policy observation, the env reward (11 terms), terminations and
resets.  The two alternate in short chunks, and each raw
chunk starts from a copy of the backend's current simulation state, so both simulate the same robots in
the same poses (a fallen robot costs more contacts than a standing one) under the same machine load.

    .venv/bin/python benchmarks/bench_env.py [--envs 64 256 1024] [--chunks 20] [--chunk-steps 5]
        [--hands-envs 64 256]

The same comparison runs on tasks/hand_over.toml (two Shadow Hands and a ball, the manipulation family:
46 actuators, the state's fingertip and object entries, the appendix's three reward terms).

Goal: ratio >= 0.8 at 256 envs and above, on both.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import mujoco
import numpy as np
import torch
from lapp_backends.mujoco import MujocoBackend
from mujoco import batch as mj_batch

from lapp_cli.env import TaskEnv
from lapp_cli.validate import load_task

PLANE = Path(__file__).resolve().parents[1] / "tasks" / "plane.toml"
HANDS = PLANE.with_name("hand_over.toml")

ACTION_STD = 0.5  # policy-like jitter: targets within ~0.1 rad of the default pose
STAGE = int(mujoco.mjtStage.mjSTAGE_VEL)  # as the backend ends its steps


def raw_chunk(backend: MujocoBackend, raw: mj_batch.Batch, noise: np.ndarray) -> float:
    raw.state[:] = backend.batch.state  # the backend's robots, as they are now
    ctrl = raw.bind("ctrl")
    scale = backend.sim.control.action_scale
    start = time.perf_counter()
    for step_noise in noise:
        ctrl[:] = backend.default_joint_pos + scale * step_noise
        raw.step(nstep=backend.decimation, stage=STAGE)
    return time.perf_counter() - start


def env_chunk(env: TaskEnv, actions: torch.Tensor) -> float:
    start = time.perf_counter()
    for step_actions in actions:
        env.step(step_actions)  # physics + named state + reward + resets + observation
    return time.perf_counter() - start


def measure(num_envs: int, chunks: int, chunk_steps: int, task: Path = PLANE) -> dict[str, float]:
    env = TaskEnv(load_task(task, [f"sim.num_envs={num_envs}"]))
    backend = env.backend
    assert isinstance(backend, MujocoBackend)
    raw = mj_batch.Batch(backend.model, num_envs, nthread=backend.nthread, persistent=True)
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
    shape = (chunk_steps, num_envs, backend.num_actions)
    raw_time = env_time = 0.0
    for k in range(chunks + 1):  # the first chunk warms up and is not counted
        r = raw_chunk(backend, raw, rng.normal(size=shape) * ACTION_STD)
        e = env_chunk(env, torch.randn(shape, generator=gen) * ACTION_STD)
        if k:
            raw_time, env_time = raw_time + r, env_time + e
    steps = chunks * chunk_steps * num_envs
    raw_rate, env_rate = steps / raw_time, steps / env_time
    return {"raw_policy_steps_s": raw_rate, "env_policy_steps_s": env_rate, "ratio": env_rate / raw_rate,
            "raw_physics_steps_s": raw_rate * backend.decimation, "nthread": backend.nthread}


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[64, 256, 1024])
    parser.add_argument("--chunks", type=int, default=20)
    parser.add_argument("--chunk-steps", type=int, default=5, help="policy steps per chunk")
    parser.add_argument("--pybullet-envs", type=int, nargs="+", default=[64, 256])
    parser.add_argument("--no-pybullet", action="store_true", help="MuJoCo only")
    parser.add_argument("--hands-envs", type=int, nargs="*", default=[64, 256],
                        help="envs of the Shadow Hands rows (none: skip them)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    metrics: dict[str, float] = {}
    for task, sizes, prefix in ((PLANE, args.envs, ""), (HANDS, args.hands_envs, "hands_")):
        rows = {n: measure(n, args.chunks, args.chunk_steps, task) for n in sizes}
        if not rows:
            continue
        print(f"\n{task.stem}\n{'envs':>6} {'raw policy steps/s':>19} {'env steps/s':>16} {'ratio':>6} "
              f"{'raw physics/s':>14}")
        for n, m in rows.items():
            print(f"{n:>6} {m['raw_policy_steps_s']:>19.0f} {m['env_policy_steps_s']:>16.0f} {m['ratio']:>6.2f} "
                  f"{m['raw_physics_steps_s']:>14.0f}")
            for key in ("raw_policy_steps_s", "env_policy_steps_s", "ratio"):
                metrics[f"{prefix}{key}_{n}"] = round(m[key], 3 if key == "ratio" else 1)
        metrics["nthread"] = next(iter(rows.values()))["nthread"]
    if not args.no_pybullet:  # the second backend beside MuJoCo, full TaskEnv step on both, same run
        from bench_pybullet import backends_side_by_side

        print(f"\n{'envs':>6} {'MuJoCo env steps/s':>19} {'PyBullet env steps/s':>21} {'ratio':>6}")
        for n in args.pybullet_envs:
            pb = backends_side_by_side(n, max(2, args.chunks // 3), args.chunk_steps)
            print(f"{n:>6} {pb['mujoco_steps_s']:>19.0f} {pb['pybullet_steps_s']:>21.0f} {pb['ratio']:>6.2f}")
            metrics |= {f"pybullet_env_policy_steps_s_{n}": round(pb["pybullet_steps_s"], 1),
                        f"pybullet_over_mujoco_{n}": round(pb["ratio"], 3)}
    print(json.dumps({"benchmark": "env", "metrics": metrics}))


if __name__ == "__main__":
    main()
