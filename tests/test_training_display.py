"""What `lapp train` tells the user while it runs: stage progress, the initial round's name, the ETA."""

from __future__ import annotations

import io
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rich.console import Console

from lapp_cli.predictor import FeatureLayout, fit_ensemble
from lapp_cli.predictor.synthetic import labelled_pairs
from lapp_cli.spec.models import PreferenceSpec, StateSpec
from lapp_cli.training.display import TrainDisplay
from lapp_cli.training.loop import Trainer
from lapp_cli.training.run import _new_run
from lapp_cli.validate import load_task

from .conftest import LAPP, ROOT, SMALL, TASKS


def plain() -> tuple[Console, io.StringIO]:
    """A console writing to a pipe-like buffer, as in a CI log."""
    out = io.StringIO()
    return Console(file=out, width=200, force_terminal=False), out


def iteration_info(iteration: int, total: int, seconds: float, waited: float = 0.0,
                   expected_wait: float = 0.0) -> dict[str, Any]:
    """One iteration's info dict as the loop hands it over (the fields the display reads)."""
    return {"iteration": iteration, "total": total, "steps_per_s": 1000.0, "env_reward": 0.0, "pref_reward": 0.0,
            "pref_reward_std": 0.0, "labels": 24, "dropped": 0, "cost_usd": 0.0, "cost_known": True, "refits": 1,
            "next_relabel": 2, "relabel_running": False, "iteration_s": seconds, "relabel_wait_s": waited,
            "relabel_eta_s": expected_wait}


def eta_of(out: io.StringIO) -> str:
    return out.getvalue().strip().splitlines()[-1].rsplit("eta ", 1)[1]


def test_the_first_eta_leaves_out_the_slow_initial_stage() -> None:
    """Setup, the initial labels and the initial fit run before the first iteration: they are no iteration's
    time, so 999 iterations of 10 ms each are 10 s left however long the start took."""
    console, out = plain()
    display = TrainDisplay(console, "plane", 0)
    time.sleep(0.3)  # the slow first stage
    display.update(iteration_info(0, 1000, seconds=0.01))
    assert eta_of(out) == "00:00:09"


def test_a_relabel_wait_counts_once_per_round_left_not_once_per_iteration() -> None:
    console, out = plain()
    display = TrainDisplay(console, "plane", 0)
    display.update(iteration_info(0, 10, seconds=1.0, expected_wait=12.0))
    # iteration 2 waited 10 s for an inline refit; one more round is expected, of about 10 s
    display.update(iteration_info(1, 10, seconds=11.0, waited=10.0, expected_wait=10.0))
    assert eta_of(out) == "00:00:18"  # 8 iterations of 1 s + one 10 s round (the plain mean: 48 s)
    display.update(iteration_info(2, 10, seconds=1.0, expected_wait=10.0))
    assert eta_of(out) == "00:00:17"


def test_an_eta_past_a_day_is_not_wrapped() -> None:
    console, out = plain()
    display = TrainDisplay(console, "plane", 0)
    display.update(iteration_info(0, 1000, seconds=100.0))
    assert eta_of(out) == "27:45:00"


def test_fit_progress_shows_members_epochs_and_validation_accuracy_while_it_runs() -> None:
    """A real ensemble fit reporting to the panel of a terminal: each frame names the stage, the members done
    out of all, the current member's epoch and its validation accuracy."""
    console = Console(file=io.StringIO(), width=160, force_terminal=True)
    display = TrainDisplay(console, "plane", 0)
    spec = PreferenceSpec(layers=1, embed_dim=16, heads=2, ensemble_size=3, keep=2, n_min=2, n_max=3)
    layout = FeatureLayout.from_spec(StateSpec())
    pairs = labelled_pairs(40, seed=3)
    frames: list[str] = []
    with display, display.fitting("initial fit", spec.ensemble_size, spec.n_max, foreground=True) as on_epoch:
        def watched(*args: Any) -> None:
            on_epoch(*args)
            frame = Console(file=io.StringIO(), width=160, force_terminal=False)
            frame.print(display.render())
            frames.append(frame.file.getvalue())

        _, report = fit_ensemble(layout.assemble(pairs.segments), pairs.label, spec, layout=layout,
                                 on_epoch=watched)
    first = report.members[0]
    assert "initial fit" in frames[0] and "0/3 members" in frames[0]
    assert "member 0: epoch 1/3, val acc " in frames[0]
    after_first = frames[first.epochs]  # member 1's first epoch
    assert "1/3 members" in after_first and "member 1: epoch 1/3" in after_first
    assert "3/3 members" in frames[-1]
    shown = float(frames[first.epochs - 1].split("val acc ")[1].split()[0])
    assert shown == pytest.approx(first.val_accuracy, abs=1e-3)
    text = console.file.getvalue()
    epochs = ", ".join(str(m.epochs) for m in report.members)
    assert "initial fit: 3/3 members in " in text and f"epochs {epochs} (at most 3)" in text
    assert not display.stages.tasks, "a finished stage leaves the panel"


def test_labelling_progress_is_in_pairs_even_when_the_labeller_counts_prompts() -> None:
    console = Console(file=io.StringIO(), width=160, force_terminal=True)
    display = TrainDisplay(console, "plane", 0)
    with display, display.labelling("initial labels", 30, foreground=True) as report:
        report(3, 6)  # an LLM labeller: 3 of 6 prompts answered
        frame = Console(file=io.StringIO(), width=160)
        frame.print(display.render())
    assert "initial labels" in frame.file.getvalue() and "15/30 pairs" in frame.file.getvalue()


def test_off_a_terminal_a_stage_is_one_line_at_its_end_and_a_background_one_is_silent() -> None:
    console, out = plain()
    display = TrainDisplay(console, "plane", 0)
    with display.fitting("refit after iteration 20", 3, 4, foreground=False) as on_epoch:
        for member in range(3):
            for epoch in range(1, 5):
                on_epoch(member, epoch, 0.5, 0.6, 0.75, epoch == 4)
    assert out.getvalue() == "", "a background job's stage wrote between the iteration lines"
    with display.fitting("initial fit", 3, 4, foreground=True) as on_epoch:
        for member in range(3):
            for epoch in range(1, 5):
                on_epoch(member, epoch, 0.5, 0.6, 0.7 + member / 10, epoch == 4)
    lines = out.getvalue().splitlines()
    assert len(lines) == 1 and "\r" not in out.getvalue() and "\x1b" not in out.getvalue()
    assert lines[0].startswith("initial fit: 3/3 members in ")
    assert lines[0].endswith("epochs 4, 4, 4 (at most 4); member val acc 0.700-0.900")


def test_a_tiny_run_shows_the_initial_round_by_name_and_each_fit(tmp_path: Path) -> None:
    """A real 2-iteration run, its output piped: the initial labels and fit, the refit, no iteration -1, and a
    handful of plain lines (no redraws)."""
    items = [*SMALL, "train.iterations=2"]
    out = subprocess.run([LAPP, "train", str(TASKS / "plane.toml"), "--run-dir", str(tmp_path / "runs"),
                          *[a for i in items for a in ("--set", i)]], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    lines = out.stdout.splitlines()
    assert "iteration -1" not in out.stdout and " -1:" not in out.stdout
    assert "\r" not in out.stdout and "\x1b" not in out.stdout
    assert any(line.startswith("initial labels: 24 pairs in ") for line in lines), out.stdout
    assert any(line.startswith("initial fit: 3/3 members in ") and "epochs " in line and "member val acc " in line
               for line in lines), out.stdout
    assert any(line.startswith("initial round: 24 pairs, 24 usable") for line in lines), out.stdout
    assert any(line.startswith("refit after iteration 2: 3/3 members in ") for line in lines), out.stdout
    assert any(line.startswith("relabel after iteration 2: 4 pairs") for line in lines), out.stdout
    assert len(lines) <= 12, out.stdout


def test_iteration_timings_start_after_the_initial_round_and_split_off_relabel_waits(tmp_path: Path) -> None:
    spec = load_task(TASKS / "plane.toml", [*SMALL, "train.iterations=4", f"train.run_dir={str(tmp_path)!r}"])
    infos: list[dict[str, Any]] = []
    seen: list[float] = []
    trainer = Trainer(spec, _new_run(spec), on_iteration=lambda info: (infos.append(info),
                                                                      seen.append(time.perf_counter())),
                      log=lambda _msg: None)
    started = time.perf_counter()
    trainer.train()
    rounds = [r for info in infos for r in info["rounds"]]
    initial = rounds[0]
    assert initial["iteration"] == -1  # stored as before: older runs' files read the same
    # the first iteration's span begins after the initial round's fit
    assert infos[0]["iteration_s"] <= seen[0] - started - initial["fit_seconds"]
    assert infos[0]["relabel_wait_s"] == 0.0 and infos[2]["relabel_wait_s"] == 0.0
    # inline refits after iterations 2 and 4 (indices 1 and 3): the loop waited for each
    refit = next(r for r in rounds if r["iteration"] == 1)
    assert infos[1]["relabel_wait_s"] >= refit["fit_seconds"] > 0
    assert infos[1]["iteration_s"] > infos[1]["relabel_wait_s"]
    # two rounds still ahead after iteration 1, one after 2 and 3, none after the last
    assert infos[0]["relabel_eta_s"] > infos[1]["relabel_eta_s"] > 0
    assert infos[3]["relabel_eta_s"] == 0.0
    assert np.isfinite([i["iteration_s"] for i in infos]).all()


def test_lapp_fit_shows_each_members_validation_accuracy(tmp_path: Path) -> None:
    from lapp_cli.predictor.fit_command import run_fit

    spec = load_task(TASKS / "plane.toml", ["preference.layers=1", "preference.embed_dim=16", "preference.heads=2",
                                            "preference.ensemble_size=2", "preference.keep=1", "preference.n_min=1",
                                            "preference.n_max=2"])
    labels = labelled_pairs(30, seed=4).save(tmp_path / "labelled.npz")
    console, out = plain()
    report = run_fit(spec, labels, tmp_path / "fitted", console)
    bars = [line for line in out.getvalue().splitlines() if line.startswith("member ")]
    assert len(bars) == 2, out.getvalue()  # one final line per member off a terminal, no redraws
    for line, member in zip(bars, report.members, strict=True):
        assert f"val acc {member.val_accuracy:.3f}" in line
