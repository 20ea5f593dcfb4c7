"""PyBullet beside MuJoCo: full TaskEnv policy steps/s on the same task, and PyBullet's client layouts.

Part 1 builds ``tasks/plane.toml`` twice per env count, once per backend, and steps both through
``lapp_cli.env.TaskEnv`` (backend step, env reward, observation, resets) with the same random actions,
alternating short chunks so that both see the same machine load.

Part 2 compares ways of spreading PyBullet's robots over DIRECT clients, on a plane and on the slope
pyramid (a height field): one client for all, the backend's default (one robot per terrain tile, at most 16
per client), and one client per robot.  Build times are reported too: each client holds its own terrain.

    .venv/bin/python benchmarks/bench_pybullet.py [--envs 64 256] [--layout-envs 64 256] [--chunks 6]
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path
from typing import Any

import torch
from lapp_backends.pybullet import PybulletBackend
from lapp_backends.pybullet.backend import MAX_ROBOTS_PER_CLIENT

from lapp_cli.env import TaskEnv
from lapp_cli.validate import load_task

ROOT = Path(__file__).resolve().parents[1]
ACTION_STD = 0.5  # policy-like jitter around the default pose


def build(overrides: list[str], factory: Any = None) -> tuple[TaskEnv, float]:
    spec = load_task(ROOT / "tasks" / "plane.toml", overrides)
    start = time.perf_counter()
    env = TaskEnv(spec, backend_factory=factory)
    return env, time.perf_counter() - start


def chunk(env: TaskEnv, actions: torch.Tensor) -> float:
    start = time.perf_counter()
    for step_actions in actions:
        env.step(step_actions)
    return time.perf_counter() - start


def race(envs: dict[str, TaskEnv], chunks: int, chunk_steps: int) -> dict[str, float]:
    """Policy steps/s of each env, stepped in alternating chunks; the first chunk warms up."""
    gen = torch.Generator().manual_seed(0)
    spent = dict.fromkeys(envs, 0.0)
    for k in range(chunks + 1):
        for name, env in envs.items():
            t = chunk(env, torch.randn(chunk_steps, env.num_envs, env.num_actions, generator=gen) * ACTION_STD)
            if k:
                spent[name] += t
    return {name: chunks * chunk_steps * envs[name].num_envs / spent[name] for name in envs}


def backends_side_by_side(n: int, chunks: int, chunk_steps: int) -> dict[str, float]:
    overrides = [f"sim.num_envs={n}"]
    mujoco, mujoco_build = build(overrides)
    pybullet, pybullet_build = build([*overrides, "sim.backend=pybullet"])
    rates = race({"mujoco": mujoco, "pybullet": pybullet}, chunks, chunk_steps)
    info = pybullet.backend.info()
    for env in (mujoco, pybullet):
        env.close()
    return {"mujoco_steps_s": rates["mujoco"], "pybullet_steps_s": rates["pybullet"],
            "ratio": rates["pybullet"] / rates["mujoco"], "mujoco_build_s": mujoco_build,
            "pybullet_build_s": pybullet_build, "pybullet_clients": info["clients"]}


def layouts(n: int, terrain: str, chunks: int, chunk_steps: int, per_robot: bool) -> dict[str, dict[str, float]]:
    choices: dict[str, int | None] = {"one_client": n, "default": None}
    if per_robot:
        choices["client_per_robot"] = 1
    envs, builds = {}, {}
    for name, per in choices.items():
        factory = functools.partial(PybulletBackend, robots_per_client=per)
        envs[name], builds[name] = build([f"sim.num_envs={n}", "sim.backend=pybullet",
                                          f"sim.terrain.type={terrain!r}"], factory)
    rates = race(envs, chunks, chunk_steps)
    out = {name: {"steps_s": rates[name], "build_s": builds[name], "clients": len(envs[name].backend.clients)}
           for name in choices}
    for env in envs.values():
        env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[64, 256])
    parser.add_argument("--layout-envs", type=int, nargs="+", default=[64, 256])
    parser.add_argument("--per-robot-max-envs", type=int, default=64,
                        help="largest env count for the client-per-robot layout (each client builds the terrain)")
    parser.add_argument("--layout-terrains", nargs="+", default=["plane", "slope"])
    parser.add_argument("--chunks", type=int, default=6)
    parser.add_argument("--chunk-steps", type=int, default=5, help="policy steps per chunk")
    args = parser.parse_args()
    torch.set_num_threads(1)
    metrics: dict[str, float] = {}

    print("Full TaskEnv step, tasks/plane.toml (policy steps/s; build = env construction, s)")
    print(f"{'envs':>6} {'MuJoCo':>9} {'PyBullet':>9} {'PB/MJ':>6} {'MJ build':>9} {'PB build':>9} {'PB clients':>11}")
    for n in args.envs:
        m = backends_side_by_side(n, args.chunks, args.chunk_steps)
        print(f"{n:>6} {m['mujoco_steps_s']:>9.0f} {m['pybullet_steps_s']:>9.0f} {m['ratio']:>6.2f} "
              f"{m['mujoco_build_s']:>9.2f} {m['pybullet_build_s']:>9.2f} {m['pybullet_clients']:>11}")
        for key, value in m.items():
            metrics[f"{key}_{n}"] = float(value)

    print(f"\nPyBullet client layouts (default: one robot per terrain tile, <= {MAX_ROBOTS_PER_CLIENT} per client)")
    print(f"{'envs':>6} {'terrain':>8} {'layout':>17} {'clients':>8} {'steps/s':>8} {'build s':>8}")
    for n in args.layout_envs:
        for terrain in args.layout_terrains:
            rows = layouts(n, terrain, args.chunks, args.chunk_steps, per_robot=n <= args.per_robot_max_envs)
            for name, m in rows.items():
                print(f"{n:>6} {terrain:>8} {name:>17} {m['clients']:>8} {m['steps_s']:>8.0f} {m['build_s']:>8.2f}")
                for key, value in m.items():
                    metrics[f"layout_{terrain}_{name}_{key}_{n}"] = float(value)
    print(json.dumps({"benchmark": "pybullet", "metrics": metrics}))


if __name__ == "__main__":
    main()
