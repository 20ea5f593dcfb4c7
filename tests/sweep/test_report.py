"""The sweep report: aggregation over seeds with known values, the time to criterion, curves, rows per folder,
reward panels from the run folders' events."""

from __future__ import annotations

import json
import subprocess
import textwrap
from pathlib import Path

import numpy as np
import pytest

from lapp_cli.sweep.report import figure, load_summary, markdown, metric_curve, reward_curve
from lapp_cli.sweep.spec import load_sweep
from lapp_cli.sweep.trials import SweepDir, expand
from tests.conftest import LAPP, ROOT

RESULTS = ROOT / "results"


@pytest.mark.unit
def test_reward_panels_come_from_the_run_folders_events_where_they_are_left(tmp_path: Path) -> None:
    from torch.utils.tensorboard import SummaryWriter

    summary = load_summary([RESULTS / "plane"], ["velocity_error"])
    run = tmp_path / "run"
    with SummaryWriter(log_dir=str(run / "events")) as writer:
        for it in range(5):
            writer.add_scalar("reward/env_step_mean", 0.1 * it, it)
    summary["cells"][0]["seeds"][0]["run"] = str(run)  # one LAPP seed still has its run folder
    fig, notes = figure(summary, ["velocity_error"])
    titles = {ax.get_title(): ax for ax in fig.axes}
    assert list(titles) == ["env reward", "velocity_error"]
    assert titles["env reward"].get_ylabel() == "r_E per env step"
    assert titles["env reward"].get_legend().get_texts()[0].get_text() == "plane / lapp (1 of 3 seeds)"
    assert [n.split(" (")[0] for n in notes] == ["left out of the curves: preference reward"]


def lapp(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def _synthetic_sweep(tmp_path: Path, name: str = "synthetic", criterion: bool = True) -> SweepDir:
    """Three seeds of two settings with known metric values at iterations 10, 20, 30."""
    folder = tmp_path / name
    spec_text = textwrap.dedent("""
        [sweep]
        tasks = ["plane"]
        seeds = [0, 1, 2]
        [settings]
        fast = []
        slow = []
        [eval]
        metrics = ["velocity_tracking"]
        """) + ("[eval.criterion]\nvelocity_error = { max = 0.1 }\n" if criterion else "")
    path = tmp_path / f"{name}.toml"
    path.write_text(spec_text)
    sweep = SweepDir(folder)
    trials = sweep.create(spec_text, expand(load_sweep(path)))
    errors = {"fast": [[0.5, 0.08, 0.05], [0.5, 0.2, 0.09], [0.5, 0.3, 0.2]],
              "slow": [[0.6, 0.5, 0.4], [0.6, 0.5, 0.09], [0.6, 0.5, 0.3]]}
    for trial in trials:
        rows = [{"iteration": 10 * (k + 1), "env_steps": 1000 * (k + 1), "minutes": 2.0 * (k + 1),
                 "labels": 100 * (k + 1),
                 "metrics": {"velocity_error": {"mean": e, "std": 0.0}}}
                for k, e in enumerate(errors[trial.setting][trial.seed])]
        trial.state = "evaluated"
        sweep.save(trial)
        sweep.save_eval(trial.id, rows)
    return sweep


@pytest.mark.e2e
def test_the_report_aggregates_seeds_and_the_time_to_criterion_exactly(tmp_path: Path) -> None:
    sweep = _synthetic_sweep(tmp_path)
    summary = load_summary([sweep.path])
    fast, slow = summary["cells"]
    last = fast["checkpoints"][-1]["metrics"]["velocity_error"]
    assert last["n"] == 3 and last["mean"] == pytest.approx((0.05 + 0.09 + 0.2) / 3)
    assert last["std"] == pytest.approx(0.0776, abs=1e-4)
    assert [s["reached"] and s["reached"]["iteration"] for s in fast["seeds"]] == [20, 30, None]
    assert fast["to_criterion"] == {"reached": 2, "of": 3, "minutes_median": 6.0, "env_steps_median": 3000,
                                    "labels_median": 300}
    # one seed of three reached: the median seed did not
    assert slow["to_criterion"] == {"reached": 1, "of": 3, "minutes_median": None, "env_steps_median": None,
                                    "labels_median": None}
    table = markdown(summary)
    assert "| plane | fast | 3 | 30 | 0.113 ± 0.078 | 2/3 | 6.0 | 3,000 | 300 |" in table
    assert "| plane | slow | 3 | 30 | 0.263 ± 0.16 | 1/3 | not reached | not reached | not reached |" in table
    out = lapp("report", str(sweep.path), "--out", str(tmp_path / "report"))
    assert out.returncode == 0, out.stderr
    # --metric takes the eval's group names as the sweep file's [eval] does: velocity_tracking is its two rows
    grouped = lapp("report", str(sweep.path), "--metric", "velocity_tracking", "--json")
    assert grouped.returncode == 0, grouped.stderr
    assert "velocity_error" in json.loads(grouped.stdout)["cells"][0]["checkpoints"][-1]["metrics"]
    assert (tmp_path / "report" / "curves.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "report" / "report.json").read_text())["cells"][0]["to_criterion"]["reached"] == 2


@pytest.mark.unit
def test_a_cell_two_folders_share_gets_one_row_per_folder_named_by_its_folder(tmp_path: Path) -> None:
    before = _synthetic_sweep(tmp_path, "before", criterion=False)
    after = _synthetic_sweep(tmp_path, "after")
    summary = load_summary([before.path, after.path])
    assert [c["setting"] for c in summary["cells"]] == [f"fast ({before.path})", f"slow ({before.path})",
                                                        f"fast ({after.path})", f"slow ({after.path})"]
    table = markdown(summary)
    # the folder without a criterion has no time to it; the one with it keeps its own
    assert f"| plane | fast ({before.path}) | 3 | 30 | 0.113 ± 0.078 | – | – | – | – |" in table
    assert f"| plane | fast ({after.path}) | 3 | 30 | 0.113 ± 0.078 | 2/3 | 6.0 | 3,000 | 300 |" in table
    assert "Criterion: velocity_error ≤ 0.1" in table
    # cells only one folder has keep their plain setting name
    assert [c["setting"] for c in load_summary([after.path])["cells"]] == ["fast", "slow"]


@pytest.mark.unit
def test_a_metric_curve_bands_the_seed_range_never_past_what_a_seed_measured(tmp_path: Path) -> None:
    fast = load_summary([_synthetic_sweep(tmp_path).path])["cells"][0]
    steps, mean, band = metric_curve(fast, "velocity_error")
    assert steps == [10, 20, 30]
    assert band.tolist() == [[0.5, 0.08, 0.05], [0.5, 0.3, 0.2]]  # mean - std at 30 would be 0.035
    assert mean[0] == pytest.approx(0.5)


@pytest.mark.unit
def test_a_curve_leaves_out_a_checkpoint_only_some_seeds_were_evaluated_at(tmp_path: Path) -> None:
    sweep = _synthetic_sweep(tmp_path)
    stopped = sweep.load_eval("plane-fast-s0")  # seed 0 was stopped at 13 and that checkpoint evaluated
    stopped.insert(1, {**stopped[0], "iteration": 13, "metrics": {"velocity_error": {"mean": 9.0, "std": 0.0}}})
    sweep.save_eval("plane-fast-s0", stopped)
    fast = load_summary([sweep.path])["cells"][0]
    assert [p["iteration"] for p in fast["checkpoints"]] == [10, 13, 20, 30]  # the table keeps it, with 1 seed
    steps, mean, _ = metric_curve(fast, "velocity_error")
    assert steps == [10, 20, 30] and mean[-1] == pytest.approx((0.05 + 0.09 + 0.2) / 3)


@pytest.mark.e2e
def test_a_damaged_sweep_folder_is_one_clear_error(tmp_path: Path) -> None:
    sweep = _synthetic_sweep(tmp_path)
    (sweep.trial_dir("plane-fast-s1") / "eval.json").write_text('{"checkpoints": [{"iteration": "x"')
    out = lapp("report", str(sweep.path))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "plane-fast-s1/eval.json" in out.stderr and "damaged or not JSON" in out.stderr
    out = lapp("report", str(tmp_path))
    assert out.returncode == 2 and "not a sweep folder" in out.stderr


@pytest.mark.unit
def test_a_reward_curve_counts_the_seeds_whose_events_are_left(tmp_path: Path) -> None:
    fast = load_summary([_synthetic_sweep(tmp_path).path])["cells"][0]
    logged = {"a": (np.array([1, 2, 3]), np.array([0.0, 1.0, 2.0])), "b": (np.array([2, 3]), np.array([3.0, 4.0]))}
    runs = dict(zip([s["id"] for s in fast["seeds"]], ["a", "b", None], strict=True))
    for seed in fast["seeds"]:
        seed["run"] = runs[seed["id"]]
    steps, mean, band, seeds = reward_curve(fast, "env", lambda run: {"env": logged[run]} if run else {})
    assert (steps, seeds) == ([2, 3], 2)  # seed 2's run folder is gone: the curve is two seeds', and says so
    assert mean.tolist() == [2.0, 3.0] and band.tolist() == [[1.0, 2.0], [3.0, 4.0]]
    assert reward_curve(fast, "missing", lambda run: {}) is None
