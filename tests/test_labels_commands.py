"""`lapp label` functions: the dry run (no network) and labelling a saved pair file."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from lapp_cli.labels.commands import labelling_schedule, run_label, run_label_dry_run
from lapp_cli.labels.loopback import LoopbackServer
from lapp_cli.pairs import PairSet
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task

GO2_STATE = schema_for("go2")  # the legged family's state schema, as the Go2 has it

TASKS = Path(__file__).resolve().parents[1] / "tasks"
NAMES = ("command", "base_lin_vel", "base_ang_vel", "base_height", "base_rpy", "feet_contacts",
         "projected_gravity", "feet_slip_speed")


def saved_pairs(path: Path, n: int = 12) -> Path:
    rng = np.random.default_rng(0)
    segs = {name: rng.normal(0, 0.3, (n, 2, 24, *GO2_STATE.describe(name).shape)) for name in NAMES}
    segs["projected_gravity"][..., 2] = -1.0
    return PairSet.new(segs, meta={"dt": 0.02, "task": "plane"}).save(path)


def console() -> Console:
    return Console(file=io.StringIO(), record=True, width=160)


def test_dry_run_shows_the_first_prompt_and_prices_the_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spec = load_task(TASKS / "plane.toml")
    out = console()
    with LoopbackServer() as server:
        monkeypatch.setenv("LAPP_DRY_KEY", "sk-dry")
        spec.llm = spec.llm.model_copy(update={"labeller": "openai/test-model", "api_base": server.url,
                                               "api_key_env": "LAPP_DRY_KEY", "price_input_per_mtok": 0.15,
                                               "price_output_per_mtok": 0.6, "cache": str(tmp_path / "c")})
        info = run_label_dry_run(spec, saved_pairs(tmp_path / "pairs.npz"), out)
        assert server.requests == []  # no network
    text = out.export_text()
    assert "system message" in text and "Pair 5" in text and "Pair 6" not in text
    assert info["run_pairs"] == labelling_schedule(spec) == 300 + 10 * 2000  # initial + per iteration x 2000
    assert info["run_prompts"] == (300 + 10 * 2000) // 5 and info["prices"] == "task file prices"
    assert 0 < info["system_tokens"] < info["tokens_per_prompt"] < info["other_style_tokens"]
    assert info["run_cost_max"] == pytest.approx(info["run_prompts"] * info["prompt_cost_max"])
    assert info["prompt_cost_expected"] < info["prompt_cost_max"]
    assert "tokens per pair" in text and "cost of the run" in text


def test_dry_run_for_the_scripted_labeller_uses_the_reference_model_prices(tmp_path: Path) -> None:
    spec = load_task(TASKS / "plane.toml")
    info = run_label_dry_run(spec, saved_pairs(tmp_path / "pairs.npz"), console())
    assert info["model"] == "gpt-4o-mini" and info["prices"] == "litellm price map"
    assert info["run_cost_expected"] > 0


def test_run_label_writes_the_labelled_pair_file(tmp_path: Path) -> None:
    spec = load_task(TASKS / "plane.toml")
    out = console()
    batch = run_label(spec, saved_pairs(tmp_path / "pairs.npz"), tmp_path / "labels.npz", out)
    back = PairSet.load(tmp_path / "labels.npz")
    np.testing.assert_array_equal(back.label, batch.label)
    assert back.labelled.all() and back.meta["labels"]["labeller"] == "scripted"
    assert back.meta["task"] == "plane"
    text = out.export_text()
    assert "label 0 (first better)" in text and "12 usable labels, 0 dropped" in text


def test_dry_run_without_segments_rolls_out_the_backend_with_a_random_policy() -> None:
    import torch

    from lapp_cli.labels.commands import rollout_pairs

    torch.set_num_threads(1)
    spec = load_task(TASKS / "plane.toml")
    pairs = rollout_pairs(spec, 3)
    assert len(pairs) == 3 and pairs.segment_length == 24 and pairs.meta["rollout"] == "random policy"
    for name in ("base_lin_vel", "feet_contacts", "projected_gravity", "feet_slip_speed"):
        assert np.isfinite(pairs.segments[name]).all()
    assert not np.allclose(pairs.segments["base_lin_vel"][:, 0], pairs.segments["base_lin_vel"][:, 1])
    out = console()
    info = run_label_dry_run(spec, None, out)
    assert "Pair 5" in out.export_text() and info["tokens_per_prompt"] > info["system_tokens"] > 0
