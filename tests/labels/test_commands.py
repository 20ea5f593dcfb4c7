"""`lapp label` functions: the dry run (no network) and its bill, labelling a saved pair file, rollouts of a
random policy, and each shipped task's budget cap against its default schedule."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from lapp_cli.labels.commands import (
    budget_warning,
    cap_reached,
    estimate_bill,
    labelling_schedule,
    rollout_pairs,
    run_label,
    run_label_dry_run,
)
from lapp_cli.labels.loopback import LoopbackServer
from lapp_cli.pairs import PairSet
from lapp_cli.prompts import import_litellm
from lapp_cli.validate import load_task
from tests.conftest import TASKS, saved_pairs


def console() -> Console:
    return Console(file=io.StringIO(), record=True, width=160)


@pytest.mark.integration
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


@pytest.mark.unit
def test_dry_run_for_the_scripted_labeller_uses_the_reference_model_prices(tmp_path: Path) -> None:
    spec = load_task(TASKS / "plane.toml")
    info = run_label_dry_run(spec, saved_pairs(tmp_path / "pairs.npz"), console())
    assert info["model"] == "gpt-4o-mini" and info["prices"] == "litellm price map"
    assert info["run_cost_expected"] > 0


@pytest.mark.unit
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


@pytest.mark.integration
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


PLANE = str(TASKS / "plane.toml")


@pytest.mark.unit
def test_nothing_is_said_for_the_free_scripted_teacher() -> None:
    spec = load_task(PLANE, ["llm.max_cost_usd=0.01"])
    assert budget_warning(spec) is None


@pytest.mark.integration
@pytest.mark.parametrize("task", sorted(p.stem for p in TASKS.glob("*.toml")))
def test_each_shipped_task_caps_above_its_default_schedules_bill(task: str) -> None:
    import torch

    torch.set_num_threads(1)
    spec = load_task(TASKS / f"{task}.toml", ["llm.labeller='openai/gpt-4o-mini'"])
    assert spec.preference.enabled, f"{task}: every shipped task labels, so every one has a bill to cap"
    bill = estimate_bill(spec, rollout_pairs(spec, spec.prompt.pairs_per_prompt))
    assert cap_reached(spec, bill) is None
    # even if every reply ran to max_tokens, with a quarter to spare for a policy's longer prompts
    assert 1.25 * bill["run_cost_max"] <= spec.llm.max_cost_usd, (bill["run_cost_max"], spec.llm.max_cost_usd)
    assert budget_warning(spec) is None


@pytest.mark.unit
def test_the_dry_run_bills_the_decayed_schedule_at_litellm_prices(tmp_path: Path) -> None:
    spec = load_task(TASKS / "plane.toml", ["preference.queries.rule='disagreement'",
                                            "preference.queries.candidates=4", "preference.queries.decay=0.8",
                                            "train.iterations=400"])
    out = console()
    info = run_label_dry_run(spec, saved_pairs(tmp_path / "pairs.npz"), out)
    run_pairs = 300 + 20 * sum(max(1, round(10 * 0.8**r)) for r in range(20))
    assert info["run_pairs"] == labelling_schedule(spec) == run_pairs
    assert info["run_prompts"] == math.ceil(run_pairs / 5) and info["prices"] == "litellm price map"
    # gpt-4o-mini's prices from litellm's bundled map, one call with n = 15 samples
    inp, _ = import_litellm().cost_per_token(model="gpt-4o-mini", prompt_tokens=1_000_000, completion_tokens=0)
    _, outp = import_litellm().cost_per_token(model="gpt-4o-mini", prompt_tokens=0, completion_tokens=1_000_000)
    worst = (int(info["tokens_per_prompt"] * 1.05) + 16) * inp / 1e6 + 15 * spec.llm.max_tokens * outp / 1e6
    assert info["prompt_cost_max"] == pytest.approx(worst, rel=1e-9)
    assert info["run_cost_max"] == pytest.approx(worst * info["run_prompts"], rel=1e-9)
    text = out.export_text()
    assert "by disagreement among 4x candidates" in text and "with a prompt cache" in text


@pytest.mark.unit
@pytest.mark.parametrize("task", ["plane", "bounding"])
def test_a_prompt_cache_saves_on_the_system_message_only_from_1024_tokens(task: str, tmp_path: Path) -> None:
    spec = load_task(TASKS / f"{task}.toml")
    info = run_label_dry_run(spec, saved_pairs(tmp_path / "pairs.npz"), console())
    litellm = import_litellm().get_model_info("gpt-4o-mini")
    inp, cached, outp = (litellm[k] for k in ("input_cost_per_token", "cache_read_input_token_cost",
                                              "output_cost_per_token"))
    system, tokens, reply = info["system_tokens"], info["tokens_per_prompt"], info["reply_tokens"]
    one = (tokens - system) * inp + system * (cached if system >= 1024 else inp) + 15 * reply * outp
    assert info["prefix_cacheable"] == (system >= 1024)
    assert info["run_cost_cached_prefix"] == pytest.approx(one * info["run_prompts"], rel=1e-9)
