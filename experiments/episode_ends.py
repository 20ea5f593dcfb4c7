"""Where a checkpoint's eval episodes end: how far from the spawn, on what ground, and whether they fell.

The same episodes `lapp eval` scores (deterministic policy, the task's default command unless --command,
one episode per env, the run's seed), so each line belongs to one episode of its fall rate:

    python experiments/episode_ends.py RUN --checkpoint 300 --episodes 8

Columns: episode length (s), base displacement from the spawn along x and y (m), the ground height under the
base at the spawn, its lowest, and at the end (m), and "fell" when the episode ended in a termination.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from lapp_cli.evaluation.episodes import run_episodes
from lapp_cli.evaluation.policy import load_policy
from lapp_cli.spec.errors import SpecError
from lapp_cli.training.rundir import RunDir


def episode_ends(run: Path, checkpoint: str, episodes: int, command: float | None) -> list[dict[str, float]]:
    with load_policy(RunDir(run), checkpoint, num_envs=episodes, command=command) as loaded:
        recorded = run_episodes(loaded, ["base_pos", "ground_height"])
    rows = []
    for data, fell, length in zip(recorded.data, recorded.terminated, recorded.lengths_s, strict=True):
        pos, ground = data["base_pos"], data["ground_height"].reshape(len(data["base_pos"]), -1)[:, 0]
        rows.append({"length_s": float(length), "dx": float(pos[-1, 0] - pos[0, 0]),
                     "dy": float(pos[-1, 1] - pos[0, 1]), "ground_start": float(ground[0]),
                     "ground_min": float(ground.min()), "ground_end": float(ground[-1]), "fell": bool(fell)})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a run folder (runs/TASK/STAMP_SEED)")
    parser.add_argument("--checkpoint", default="latest", help="iterations completed, or 'latest'")
    parser.add_argument("--episodes", type=int, default=8, help="episodes, one per env (lapp eval's)")
    parser.add_argument("--command", type=float, default=None, help="forward command, m/s (the task's default)")
    args = parser.parse_args()
    try:
        rows = episode_ends(args.run, args.checkpoint, args.episodes, args.command)
    except (SpecError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    print("episode | length, s | dx, m | dy, m | ground at spawn / lowest / end, m | fell")
    for i, r in enumerate(rows):
        print(f"{i} | {r['length_s']:.2f} | {r['dx']:+.2f} | {r['dy']:+.2f} | {r['ground_start']:+.2f} / "
              f"{r['ground_min']:+.2f} / {r['ground_end']:+.2f} | {'fell' if r['fell'] else '-'}")
    dx = np.array([r["dx"] for r in rows])
    print(f"fell in {sum(r['fell'] for r in rows)} of {len(rows)}; dx {dx.min():+.2f} to {dx.max():+.2f} m")


if __name__ == "__main__":
    main()
