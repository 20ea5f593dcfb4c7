"""Sweep trials: tasks by settings by seeds, settings that name their tasks, trials of a changed task file."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from lapp_cli.spec.errors import SpecError
from lapp_cli.sweep.commands import check_trials
from lapp_cli.sweep.spec import load_sweep
from lapp_cli.sweep.trials import SweepDir, Trial, expand
from tests.conftest import LAPP, ROOT, sweep_file


def lapp(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([LAPP, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


@pytest.mark.unit
def test_a_sweep_expands_tasks_by_settings_by_seeds_with_the_sweep_overrides_first(tmp_path: Path) -> None:
    path = sweep_file(tmp_path, """
        [sweep]
        tasks = ["plane", "bounding"]
        seeds = [0, 1]
        set = ["train.save_interval=25"]
        [settings]
        lapp = []
        ppo = ["preference.enabled=false"]
        """)
    spec = load_sweep(path)
    trials = expand(spec)
    assert spec.sweep.name == "tiny"
    assert [t.id for t in trials] == ["plane-lapp-s0", "plane-lapp-s1", "plane-ppo-s0", "plane-ppo-s1",
                                      "bounding-lapp-s0", "bounding-lapp-s1", "bounding-ppo-s0", "bounding-ppo-s1"]
    assert trials[2].overrides == ["train.save_interval=25", "preference.enabled=false"]


@pytest.mark.e2e
def test_a_setting_that_names_its_tasks_runs_on_those_only_and_an_unknown_one_is_refused(tmp_path: Path) -> None:
    body = """
        [sweep]
        tasks = ["cadence_high", "cadence_low"]
        seeds = [0]
        [settings]
        lapp = []
        ppo = { set = ["preference.enabled=false"], tasks = ["cadence_high"] }
        """
    trials = expand(load_sweep(sweep_file(tmp_path, body)))
    assert [t.id for t in trials] == ["cadence_high-lapp-s0", "cadence_high-ppo-s0", "cadence_low-lapp-s0"]
    assert trials[1].overrides == ["preference.enabled=false"]
    out = lapp("sweep", str(sweep_file(tmp_path, body.replace('tasks = ["cadence_high"]', 'tasks = ["plane"]'))),
               "--dry-run")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "settings.ppo.tasks: 'plane' is not one of sweep.tasks" in out.stderr


@pytest.mark.unit
def test_a_trial_trained_before_its_task_file_changed_is_refused_not_mixed_in(tmp_path: Path) -> None:
    path = sweep_file(tmp_path, """
        [sweep]
        tasks = ["bounding"]
        seeds = [0]
        [settings]
        lapp = []
        """)
    spec = load_sweep(path)
    trials = expand(spec)
    check_trials(spec, trials, path)
    before = trials[0].spec_digest
    assert before is not None and len(before) == 64
    longer = load_sweep(path, ["sweep.iterations=1500"])  # a longer sweep trains the same trials on
    again = expand(longer)
    check_trials(longer, again, path)
    assert again[0].spec_digest == before
    sweep = SweepDir(tmp_path / "s")
    sweep.create("", trials)
    changed = expand(spec)
    changed[0].spec_digest = "0" * 64  # what the trial would train after an edit of tasks/bounding.toml
    assert sweep.create("", changed)[0].spec_digest == "0" * 64  # it had not started: it trains the new spec
    sweep.save(Trial(**{**vars(trials[0]), "state": "stopped", "run": str(tmp_path / "run")}))  # now it has
    with pytest.raises(SpecError, match="trained on another version of task 'bounding'"):
        sweep.create("", changed)
    sweep.save(Trial(**{**vars(trials[0]), "state": "stopped", "run": str(tmp_path / "run"), "spec_digest": None}))
    kept = sweep.create("", changed)[0]  # a trial of a folder from before digests is taken as it is
    assert kept.spec_digest is None and kept.state == "stopped"
