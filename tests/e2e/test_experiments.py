"""experiments/predictor_groups.py: what a real run's predictor pays, per group and per unit of a criterion."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import numpy as np
import pytest

from lapp_cli.training.rundir import RunDir
from tests.conftest import ROOT
from tests.e2e.conftest import EVAL_RUNS

pytestmark = pytest.mark.xdist_group(EVAL_RUNS)


SCRIPT = ROOT / "experiments" / "predictor_groups.py"


def _script_module():
    spec = importlib.util.spec_from_file_location("predictor_groups", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.unit
def test_per_unit_recovers_each_criterion_s_own_slope_with_the_others_held_fixed() -> None:
    rng = np.random.default_rng(0)
    cadence = rng.uniform(1, 4, 500)
    speed_error = 0.5 * cadence + rng.normal(0, 0.1, 500)  # correlated with cadence, as in a real dataset
    reward = 0.02 * cadence - 0.08 * speed_error + 0.3
    per_unit = _script_module().per_unit
    slopes = per_unit(reward, {"cadence": cadence, "velocity_error": speed_error})
    assert list(slopes) == ["cadence", "velocity_error"]
    assert abs(slopes["cadence"] - 0.02) < 1e-9 and abs(slopes["velocity_error"] + 0.08) < 1e-9
    # alone, cadence would take the speed error's share too: 0.02 - 0.08 * 0.5
    alone = per_unit(reward, {"cadence": cadence})["cadence"]
    assert abs(alone - (0.02 - 0.04)) < 0.005


@pytest.mark.e2e
def test_groups_and_fit_of_a_trained_checkpoint_and_one_line_for_an_unknown_criterion(lapp_run: RunDir) -> None:
    checkpoint = lapp_run.latest_checkpoint()
    out = subprocess.run([sys.executable, str(SCRIPT), str(checkpoint), "--metric", "forward_velocity",
                          "--where", "forward_velocity>0.1", "--fit", "velocity_error,forward_velocity"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.splitlines()
    assert lines[1].startswith("group | n | r_p per step | upright") and lines[1].endswith(" | forward_velocity")
    total = int(lines[2].split(" | ")[1])
    assert lines[2].startswith("all | ") and total == 2 * 28  # both halves of the 28 kept pairs
    assert 0 <= int(lines[3].split(" | ")[1]) <= total
    assert lines[-1].startswith("r_p per step") and "velocity_error " in lines[-1] and "forward_velocity " in lines[-1]
    for args, named in ((["--fit", "cadenze"], "--fit 'cadenze'"), (["--metric", "sync_eror"], "--metric 'sync_eror'"),
                        (["--metric", "jump_height"], "base_height_max")):  # plane's segments lack its input
        bad = subprocess.run([sys.executable, str(SCRIPT), str(checkpoint), *args],
                             capture_output=True, text=True, timeout=300)
        assert bad.returncode == 2 and named in bad.stderr and "Traceback" not in bad.stderr, bad.stderr[-500:]
        assert bad.stdout == ""
