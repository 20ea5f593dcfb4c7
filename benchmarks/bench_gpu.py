"""The warp backend's speed: raw ``mujoco_warp`` stepping vs the full env step vs a whole PPO iteration.

Three rates per env count, measured one after the other in one process on the same warp device:

- raw: ``decimation`` calls of ``mjw.step`` per policy step, recorded once as a warp graph and replayed, on
  the backend's own model and data, with the PD targets written on the device (what the simulator alone can
  do);
- env: ``TaskEnv.step`` of tasks/plane.toml on ``sim.backend = "warp"`` with random actions (physics, the
  named state, the observation, the env reward, terminations and resets), with the step's graph (the
  default) and with every kernel launched from Python (``sim.warp_graph = false``);
- PPO: policy steps per second of whole PPO-baseline iterations (rollout + update), after a warm-up one.

With a CUDA device: 1024, 4096 and 8192 envs (``--envs``), labelled "cuda". Without one, warp's CPU device
with small counts, labelled "cpu (correctness only: no GPU here)": those numbers say nothing about GPU speed.

    .venv/bin/python benchmarks/bench_gpu.py                 # the one script to run on a GPU machine
    .venv/bin/python benchmarks/bench_gpu.py --envs 4096 --steps 200

Goals on a GPU (docs/gpu.md): env >= 0.8x raw at 4096 envs; >= 200k policy steps/s end to end.
Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from lapp_cli.env import TaskEnv
from lapp_cli.validate import load_task

PLANE = Path(__file__).resolve().parents[1] / "tasks" / "plane.toml"


def spec_for(num_envs: int, device: str, run_dir: str, extra: list[str] | None = None):
    return load_task(PLANE, [f"sim.num_envs={num_envs}", "sim.backend='warp'", f"sim.warp_device='{device}'",
                             f"train.run_dir='{run_dir}'", *(extra or [])])


def raw_rate(env: TaskEnv, steps: int) -> float:
    import warp as wp

    backend = env.backend
    mjw, m, d = backend._mjw, backend.wmodel, backend.wdata
    rng = np.random.default_rng(0)
    targets = [wp.array((backend.default_joint_pos + 0.125 * rng.normal(size=(env.num_envs, 12))).astype(np.float32),
                        device=backend.wp_device) for _ in range(8)]
    wp.synchronize_device(backend.wp_device)
    with wp.ScopedCapture(device=backend.wp_device) as capture:
        for _ in range(backend.decimation):
            backend._quietly(mjw.step, m, d)
    start = time.perf_counter()
    for k in range(steps):
        wp.copy(d.ctrl, targets[k % len(targets)])
        wp.capture_launch(capture.graph)
    wp.synchronize_device(backend.wp_device)
    return steps * env.num_envs / (time.perf_counter() - start)


def env_rate(env: TaskEnv, steps: int) -> float:
    actions = torch.randn(steps, env.num_envs, env.num_actions) * 0.5
    start = time.perf_counter()
    for a in actions:
        env.step(a)
    return steps * env.num_envs / (time.perf_counter() - start)


def ppo_rate(num_envs: int, device: str, iterations: int) -> float:
    from lapp_cli.training.loop import Trainer
    from lapp_cli.training.run import _new_run

    rates: list[float] = []
    with tempfile.TemporaryDirectory() as runs:
        spec = spec_for(num_envs, device, runs, ["preference.enabled=false", f"train.iterations={iterations + 1}",
                                                 f"train.save_interval={iterations + 1}"])
        trainer = Trainer(spec, _new_run(spec), on_iteration=lambda info: rates.append(info["steps_per_s"]),
                          log=lambda _m: None)
        trainer.train()
    return float(np.mean(rates[1:]))  # the first iteration compiles and warms up


def main() -> None:
    import warp as wp

    wp.config.quiet = True
    cuda = wp.get_cuda_device_count() > 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[1024, 4096, 8192] if cuda else [16, 64])
    parser.add_argument("--steps", type=int, default=100 if cuda else 10, help="policy steps per rate")
    parser.add_argument("--iterations", type=int, default=3 if cuda else 1, help="PPO iterations timed")
    args = parser.parse_args()
    device = "cuda" if cuda else "cpu"
    label = "cuda" if cuda else "cpu (correctness only: no GPU here)"
    rows = []
    for n in args.envs:
        rates = {}
        for graph in (False, True):
            with tempfile.TemporaryDirectory() as runs:
                env = TaskEnv(spec_for(n, device, runs, [f"sim.warp_graph={str(graph).lower()}"]))
                env_rate(env, 2)  # compile, record the graph, warm up
                if graph:
                    rates["raw"] = raw_rate(env, args.steps)
                rates["env" if graph else "env_launched"] = env_rate(env, args.steps)
                env.close()
        ppo = ppo_rate(n, device, args.iterations)
        rows.append({"envs": n, **rates, "ppo": ppo, "env_over_raw": rates["env"] / rates["raw"]})
    print(f"warp device: {label}")
    print(f"{'envs':>6}{'raw steps/s':>14}{'env steps/s':>14}{'env/raw':>9}{'env, no graph':>15}{'PPO steps/s':>14}")
    for r in rows:
        print(f"{r['envs']:>6}{r['raw']:>14,.0f}{r['env']:>14,.0f}{r['env_over_raw']:>9.2f}"
              f"{r['env_launched']:>15,.0f}{r['ppo']:>14,.0f}")
    at = next((r for r in rows if r["envs"] == 4096), None)
    if cuda and at is not None:
        print(f"goal env >= 0.8x raw at 4096 envs -> {'met' if at['env_over_raw'] >= 0.8 else 'NOT met'}; "
              f"goal >= 200k policy steps/s end to end -> {'met' if at['ppo'] >= 2e5 else 'NOT met'}")
    print(json.dumps({"benchmark": "gpu", "metrics": {
        "device": label, **{f"{k}_{r['envs']}": round(r[k], 3) for r in rows
                                                for k in ("raw", "env", "env_launched", "ppo", "env_over_raw")}}}))


if __name__ == "__main__":
    main()
