"""`lapp --help` wall time (median of several runs) beside `python -c pass` in the same run.

Target: `lapp --help` <= 0.5 s on a 2-core machine. The ratio shows what lapp adds on top of Python start-up.
"""

from __future__ import annotations

import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

RUNS = 9


def median_wall(cmd: list[str]) -> float:
    times = []
    for _ in range(RUNS):
        start = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    lapp = shutil.which("lapp", path=str(Path(sys.executable).parent)) or "lapp"
    subprocess.run([lapp, "--help"], check=True, capture_output=True)  # warm the file cache
    python = median_wall([sys.executable, "-c", "pass"])
    help_s = median_wall([lapp, "--help"])
    tasks_s = median_wall([lapp, "tasks", "validate", "tasks/plane.toml"])
    print(f"{'command':<34}{'median wall (s)':>16}{'x python':>10}")
    for name, t in (("python -c pass", python), ("lapp --help", help_s),
                    ("lapp tasks validate plane.toml", tasks_s)):
        print(f"{name:<34}{t:>16.3f}{t / python:>10.1f}")
    print(f"goal: lapp --help <= 0.5 s -> {'met' if help_s <= 0.5 else 'NOT met'}")
    print(json.dumps({"benchmark": "startup", "metrics": {
        "python_pass_s": round(python, 4), "lapp_help_s": round(help_s, 4),
        "lapp_tasks_validate_s": round(tasks_s, 4), "help_over_python": round(help_s / python, 2),
        "goal_help_le_0_5_s": help_s <= 0.5}}))


if __name__ == "__main__":
    main()
