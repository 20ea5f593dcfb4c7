"""`lapp report` on the kept sweep folders (results/): what it shows by default, with units, as a terminal
table that fits, as Markdown alone, and as curves without an empty panel."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from lapp_cli.evaluation.metrics import unit_of
from lapp_cli.metrics import METRICS
from lapp_cli.sweep.report import choose_metrics, figure, load_summary
from tests.conftest import LAPP, ROOT, built_in

pytestmark = pytest.mark.e2e


RESULTS = ROOT / "results"


def lapp(*args: str, columns: int | None = None) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, **({"COLUMNS": str(columns)} if columns else {})}
    return subprocess.run([LAPP, *args], cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)


@pytest.mark.parametrize(("folder", "shown"), [
    # the task's own metric first (bounding's sync_error, the cadence tasks' cadence), then speed error, foot
    # slip and falls, then the rest of the sweep's criterion
    ("labels-bounding", ["sync_error", "velocity_error", "foot_slip", "fall_rate", "touchdown_rate_FL",
                         "touchdown_rate_RL"]),
    ("cadence-on-command", ["cadence", "velocity_error", "foot_slip", "fall_rate"]),
    ("plane", ["velocity_error", "foot_slip", "fall_rate", *(f"touchdown_rate_{f}" for f in ("FL", "FR", "RL", "RR"))]),
    ("terrains", ["velocity_error", "fall_rate"]),  # the sweep measured no foot slip
])
def test_the_default_columns_are_the_sweep_file_s_own_metric_speed_slip_falls_and_its_criterion(
        folder: str, shown: list[str]) -> None:
    assert choose_metrics(load_summary([RESULTS / folder]), None) == shown
    header = lapp("report", f"results/{folder}", "--markdown").stdout.splitlines()[0]
    assert "contact fraction" not in header and "episode length" not in header


def test_every_column_names_its_quantity_and_unit() -> None:
    out = lapp("report", "results/labels-bounding", "--markdown")
    assert out.returncode == 0, out.stderr
    header = out.stdout.splitlines()[0]
    for column in ("sync error (0–2)", "velocity error (m/s)", "foot slip (m/s)", "fall rate (fraction of episodes)",
                   "touchdown rate FL (1/s)", "minutes to criterion (median)", "env steps to criterion (median)"):
        assert f"| {column} |" in header
    # every built-in metric declares its unit where it is defined; the eval's flags theirs beside them
    assert [name for name, entry in built_in(METRICS).items() if not entry.unit] == []
    assert (unit_of("contact_fraction_FL"), unit_of("cadence"), unit_of("success_rate")) == (
        "fraction of steps", "1/s", "fraction of episodes")


def test_markdown_is_the_tables_alone_and_the_same_bytes_from_any_folder(tmp_path: Path) -> None:
    first = lapp("report", "results/cadence-on-command", "--markdown")
    assert first.returncode == 0 and first.stderr == ""
    lines = first.stdout.splitlines()
    assert lines[0].startswith("| task | setting | seeds | at iteration | cadence (1/s) |")
    assert all(line.startswith("|") for line in lines[:8]) and lines[8] == "" and lines[9].startswith("Mean ± std")
    assert len(lines) == 10  # the per-checkpoint tables only with --checkpoints
    # one seed is its value alone: a std of 0 over one seed would read as agreement
    assert "| cadence_low | lapp | 1 | 500 | 3.02 | 0.134 | 0.185 | 0.125 |" in lines
    # from another working folder, by an absolute path: the same bytes, no path in them
    copy = tmp_path / "elsewhere" / "cadence-on-command"
    shutil.copytree(RESULTS / "cadence-on-command", copy)
    again = subprocess.run([LAPP, "report", str(copy), "--markdown"], cwd=tmp_path, capture_output=True, text=True,
                           timeout=120)
    assert again.stdout == first.stdout and str(tmp_path) not in again.stdout
    both = lapp("report", "results/cadence-on-command", "--markdown", "--checkpoints").stdout
    assert both.startswith(first.stdout.rstrip("\n")) and "**cadence_high / lapp** (mean ± std over seeds)" in both


@pytest.mark.parametrize("columns", [80, 120])
def test_the_terminal_table_fits_the_console_width(columns: int) -> None:
    for folder in ("plane", "terrains", "labels-bounding", "cadence-on-command"):
        out = lapp("report", f"results/{folder}", "--checkpoints", columns=columns)
        assert out.returncode == 0, out.stderr
        assert max(len(line) for line in out.stdout.splitlines()) <= columns, folder
        assert "velocity error (m/s)" in out.stdout and "|---" not in out.stdout


def test_json_and_markdown_together_is_one_clear_error() -> None:
    out = lapp("report", "results/plane", "--json", "--markdown")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip().count("\n") == 0 and "--markdown" in out.stderr


def test_a_metric_no_checkpoint_has_is_one_clear_error_naming_what_is_there() -> None:
    out = lapp("report", "results/terrains", "--metric", "velocity_error,foot_slip")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "--metric: no evaluated checkpoint has 'foot_slip'" in out.stderr and "velocity_error" in out.stderr


def test_the_curves_leave_out_a_panel_without_data_and_say_why_in_one_line(tmp_path: Path) -> None:
    out = lapp("report", "results/labels-bounding", "--out", str(tmp_path), "--markdown")
    assert out.returncode == 0, out.stderr
    assert out.stdout == lapp("report", "results/labels-bounding", "--markdown").stdout  # notes are on stderr
    left_out = [line for line in out.stderr.splitlines() if "left out" in line]
    assert left_out == ["note: left out of the curves: env reward, preference reward (no trial's run folder with "
                        "TensorBoard events is left; the kept results/ folders keep eval.json only)"]
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    assert "**bounding / every_pair** (mean ± std over seeds)" in (tmp_path / "report.md").read_text()
    fig, _ = figure(load_summary([RESULTS / "labels-bounding"]), choose_metrics(load_summary(
        [RESULTS / "labels-bounding"]), None))
    shown = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in shown] == ["sync_error", "velocity_error", "foot_slip", "fall_rate",
                                                "touchdown_rate_FL", "touchdown_rate_RL"]
    for ax in shown:
        assert ax.lines and ax.get_xlabel() == "PPO iteration"
    assert [ax.get_ylabel() for ax in shown] == ["sync error (0–2)", "velocity error (m/s)", "foot slip (m/s)",
                                                 "fall rate (fraction of episodes)", "touchdown rate FL (1/s)",
                                                 "touchdown rate RL (1/s)"]
