"""The litellm labeller against a loopback OpenAI-compatible server: real sockets, real litellm calls."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from lapp_cli.labels import LabellerError, make_labeller
from lapp_cli.labels.cost import prompt_estimate
from lapp_cli.labels.llm import LitellmLabeller, retry_after_seconds
from lapp_cli.labels.loopback import LoopbackServer
from lapp_cli.pairs import PairSet
from lapp_cli.prompts import count_tokens
from lapp_cli.spec import TaskSpec
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task
from tests.conftest import TASKS

GO2_STATE = schema_for("go2")  # the legged family's state schema, as the Go2 has it
KEY_ENV = "LAPP_TEST_LLM_KEY"
KEY = "sk-lapp-loopback-SECRET-4f9c2e7a"
NAMES = ("command", "base_lin_vel", "base_ang_vel", "base_height", "base_rpy", "feet_contacts",
         "projected_gravity", "feet_slip_speed")


def random_pairs(n: int, seed: int = 0) -> PairSet:
    rng = np.random.default_rng(seed)
    segs = {name: rng.normal(0, 0.3, (n, 2, 24, *GO2_STATE.describe(name).shape)) for name in NAMES}
    segs["feet_contacts"] = (segs["feet_contacts"] > 0).astype(float)
    segs["projected_gravity"][..., 2] = -1.0
    return PairSet.new(segs, pair_id=np.arange(1000 + seed, 1000 + seed + n), meta={"dt": 0.02})


@pytest.fixture
def server() -> Iterator[LoopbackServer]:
    with LoopbackServer() as s:
        yield s


@pytest.fixture
def spec(server: LoopbackServer, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> TaskSpec:
    monkeypatch.setenv(KEY_ENV, KEY)
    s = load_task(TASKS / "plane.toml")
    s.llm = s.llm.model_copy(update={
        "labeller": "openai/test-model", "api_base": server.url, "api_key_env": KEY_ENV,
        "cache": str(tmp_path / "cache"), "price_input_per_mtok": 0.15, "price_output_per_mtok": 0.6,
        "timeout_s": 5.0, "retries": 3, "backoff_initial_s": 0.01, "backoff_max_s": 5.0})
    return s


@pytest.mark.integration
def test_happy_path_with_n_samples_per_call(spec: TaskSpec, server: LoopbackServer) -> None:
    labeller = make_labeller(spec)
    assert isinstance(labeller, LitellmLabeller) and labeller.use_n
    pairs = random_pairs(12)
    seen: list[tuple[int, int]] = []
    from lapp_cli.labels import LabelContext

    batch = labeller.label(pairs, LabelContext(progress=lambda d, t: seen.append((d, t))))
    assert len(server.requests) == 3  # 5 + 5 + 2 pairs, one call each
    assert all(r["n"] == 15 and r["temperature"] == 1.0 and r["max_tokens"] == 64 for r in server.requests)
    assert all(a == f"Bearer {KEY}" for a in server.authorization)
    assert seen[-1] == (3, 3)
    assert batch.votes.sum(axis=1).tolist() == [15] * 12
    within = np.r_[np.arange(5), np.arange(5), np.arange(2)]  # the loopback answer: 10 of 15 say i % 2
    np.testing.assert_array_equal(batch.label, (within % 2).astype(np.float32))
    assert sorted(batch.votes.max(axis=1).tolist()) == [10] * 12
    c = batch.counts
    assert (c.requests, c.replies, c.errors, c.failed_prompts, c.cache_hits, c.ties) == (3, 45, 0, 0, 0, 0)
    assert c.final == [7, 5, 0, 0]
    assert batch.prompt_tokens == 3000 and batch.completion_tokens == 3 * 15 * 15
    assert batch.cost_usd == pytest.approx(3 * (1000 * 0.15 + 225 * 0.6) / 1e6)
    assert batch.agreement is not None and batch.agreement_pairs > 0
    out = batch.apply(pairs)
    assert out.meta["labels"]["labeller"] == "openai/test-model"


@pytest.mark.integration
def test_a_cached_prompt_prefix_is_billed_at_the_price_maps_cached_input_price(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from lapp_cli.prompts import import_litellm

    info = import_litellm().get_model_info("gpt-4o-mini")
    inp, cached, out = (info["input_cost_per_token"], info["cache_read_input_token_cost"],
                        info["output_cost_per_token"])
    assert cached < inp
    monkeypatch.setenv(KEY_ENV, KEY)
    with LoopbackServer(usage_cached_tokens=600) as server:
        s = load_task(TASKS / "plane.toml")
        s.llm = s.llm.model_copy(update={"labeller": "openai/gpt-4o-mini", "api_base": server.url,
                                         "api_key_env": KEY_ENV, "cache": str(tmp_path / "cache")})
        batch = make_labeller(s).label(random_pairs(5))
    assert len(server.requests) == 1
    assert batch.cost_usd == pytest.approx((1000 - 600) * inp + 600 * cached + 15 * 15 * out)


@pytest.mark.integration
def test_one_call_per_sample_without_n(spec: TaskSpec, server: LoopbackServer) -> None:
    spec.llm = spec.llm.model_copy(update={"use_n": False, "samples": 3})
    batch = make_labeller(spec).label(random_pairs(5))
    assert len(server.requests) == 3 and all("n" not in r for r in server.requests)
    assert batch.votes.sum(axis=1).tolist() == [3] * 5


@pytest.mark.integration
def test_rate_limit_waits_for_retry_after(spec: TaskSpec, server: LoopbackServer) -> None:
    server.faults.append(("status", 429, {"retry-after": "1"}))
    start = time.monotonic()
    batch = make_labeller(spec).label(random_pairs(5))
    elapsed = time.monotonic() - start
    assert elapsed >= 0.95  # the backoff alone would wait ~0.01 s
    assert batch.counts.retries == 1 and len(server.requests) == 2
    assert not np.isnan(batch.label).any()


@pytest.mark.unit
def test_retry_after_forms() -> None:
    assert retry_after_seconds(SimpleNamespace(litellm_response_headers={"retry-after-ms": "250"})) == 0.25
    assert retry_after_seconds(SimpleNamespace(litellm_response_headers={"retry-after": "3"})) == 3.0
    date = time.strftime("%a, %d %b %Y %H:%M:%S GMT", time.gmtime(time.time() + 30))
    assert 25 < retry_after_seconds(SimpleNamespace(litellm_response_headers={"retry-after": date})) <= 31
    assert retry_after_seconds(SimpleNamespace(litellm_response_headers={})) is None


@pytest.mark.integration
def test_server_errors_are_retried_then_counted(spec: TaskSpec, server: LoopbackServer) -> None:
    server.faults.extend([("status", 500), ("status", 503)])
    batch = make_labeller(spec).label(random_pairs(5))
    assert batch.counts.retries == 2 and not np.isnan(batch.label).any()

    spec.llm = spec.llm.model_copy(update={"retries": 1, "cache": spec.llm.cache + "-2"})
    server.faults.extend([("status", 500)] * 3)
    before = len(server.requests)
    batch = make_labeller(spec).label(random_pairs(5, seed=1))  # never raises
    assert len(server.requests) - before == 2
    assert batch.counts.request_errors == 1 and batch.counts.failed_prompts == 1
    assert np.isnan(batch.label).all() and batch.counts.dropped == 5
    assert any("InternalServerError, HTTP 500" in n for n in batch.notes)


@pytest.mark.integration
def test_a_hung_connection_times_out_and_is_retried(spec: TaskSpec, server: LoopbackServer) -> None:
    spec.llm = spec.llm.model_copy(update={"timeout_s": 0.5})
    server.faults.append("hang")
    start = time.monotonic()
    batch = make_labeller(spec).label(random_pairs(5))
    assert time.monotonic() - start >= 0.5
    assert batch.counts.retries == 1 and not np.isnan(batch.label).any()


@pytest.mark.integration
def test_garbled_and_wrong_length_replies_are_errors_not_crashes(spec: TaskSpec) -> None:
    def answer(n_pairs: int, choice: int) -> list[int] | str:
        return {0: "The first robot looks better.", 1: [0] * (n_pairs - 1), 2: [0, 1, 7, 0, 1][:n_pairs]}.get(
            choice, [1] * n_pairs)

    with LoopbackServer(answer=answer) as other:
        spec.llm = spec.llm.model_copy(update={"api_base": other.url})
        batch = make_labeller(spec).label(random_pairs(10))
        assert batch.counts.errors == 2 * 3 and batch.counts.replies == 30
        assert batch.votes.sum(axis=1).tolist() == [12] * 10 and (batch.label == 1).all()

        other.faults.append(("reply", "sure! here you go: 1, 1, 0"))  # every sample of one prompt is bad
        batch = make_labeller(spec).label(random_pairs(5, seed=3))
        assert batch.counts.errors == 15 and batch.counts.failed_prompts == 1 and np.isnan(batch.label).all()


@pytest.mark.integration
def test_a_rerun_is_served_entirely_from_the_cache(spec: TaskSpec, server: LoopbackServer) -> None:
    pairs = random_pairs(12)
    first = make_labeller(spec).label(pairs)
    sent = len(server.requests)
    again = make_labeller(spec).label(pairs)  # a new labeller, as in a new process
    assert len(server.requests) == sent
    np.testing.assert_array_equal(again.label, first.label)
    np.testing.assert_array_equal(again.votes, first.votes)
    assert again.counts.cache_hits == 45 and again.counts.requests == 0
    assert again.cost_usd == 0.0 and again.cached_cost_usd == pytest.approx(first.cost_usd)


@pytest.mark.integration
def test_the_budget_cap_holds_and_a_resumed_run_pays_only_the_rest(spec: TaskSpec) -> None:
    pairs = random_pairs(25)  # 5 prompts
    probe = make_labeller(spec)
    counted = max(count_tokens(probe.model, p.messages) for p in probe.builder.prompts(pairs))
    worst = probe.pricing.estimate(counted, 15, 64, True)
    cap = 2.5 * worst  # room for two requests, not three
    # a server that bills every request at the worst case: spending, not reserving, is what reaches the cap
    with LoopbackServer(usage_prompt_tokens=prompt_estimate(counted), usage_completion_tokens_per_choice=64) as server:
        spec.llm = spec.llm.model_copy(update={"max_cost_usd": cap, "concurrency": 8, "api_base": server.url})
        _budget_cap_holds(spec, server, pairs, cap)


def _budget_cap_holds(spec: TaskSpec, server: LoopbackServer, pairs: PairSet, cap: float) -> None:
    labeller = make_labeller(spec)
    batch = labeller.label(pairs)
    # every request the server saw is one of the two the cap allows, or a counted retry of one of them
    assert batch.counts.requests == 2 and len(server.requests) == 2 + batch.counts.retries
    assert labeller.spent_usd <= cap and batch.cost_usd <= cap
    assert batch.budget_hit and batch.counts.budget_skipped == 3
    assert int((~np.isnan(batch.label)).sum()) == 10 and batch.counts.dropped == 15
    assert any("budget cap" in n and "continuing" in n for n in batch.notes)
    assert labeller.label(pairs).counts.requests == 0  # a spent budget sends nothing more, cache still serves

    stop = spec.model_copy(deep=True)
    stop.llm = stop.llm.model_copy(update={"on_budget": "stop", "cache": spec.llm.cache + "-stop"})
    stopped = make_labeller(stop).label(pairs)  # the caller stops (lapp label exits 3, lapp train checkpoints)
    assert stopped.budget_hit and int((~np.isnan(stopped.label)).sum()) == 10
    assert "stopping" in stopped.notes[-1]

    spec.llm = spec.llm.model_copy(update={"max_cost_usd": 5.0})
    before = len(server.requests)
    resumed = make_labeller(spec).label(pairs)
    assert len(server.requests) - before == 3 + resumed.counts.retries and resumed.counts.requests == 3
    assert resumed.counts.cache_hits == 2 * 15
    assert not np.isnan(resumed.label).any()


@pytest.mark.integration
def test_missing_key_and_rejected_key_stop_with_a_clear_error(spec: TaskSpec, server: LoopbackServer,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    server.faults.append(("status", 401))
    with pytest.raises(LabellerError, match="HTTP 401"):
        make_labeller(spec).label(random_pairs(5))
    assert len(server.requests) == 1  # not retried
    monkeypatch.delenv(KEY_ENV)
    with pytest.raises(LabellerError, match=f"{KEY_ENV}.*not set"):
        make_labeller(spec).label(random_pairs(5, seed=4))
    assert len(server.requests) == 1


@pytest.mark.integration
def test_unknown_prices_report_cost_unknown(spec: TaskSpec, server: LoopbackServer) -> None:
    spec.llm = spec.llm.model_copy(update={"price_input_per_mtok": None, "price_output_per_mtok": None})
    batch = make_labeller(spec).label(random_pairs(5))
    assert batch.cost_usd is None and any("cost unknown" in n for n in batch.notes)
    assert not np.isnan(batch.label).any()


@pytest.mark.integration
def test_no_api_key_in_any_written_file(spec: TaskSpec, server: LoopbackServer, tmp_path: Path) -> None:
    import io

    from rich.console import Console

    from lapp_cli.labels.commands import run_label, run_label_dry_run

    pairs_path = random_pairs(12).save(tmp_path / "pairs.npz")
    console = Console(file=io.StringIO(), record=True, width=200)
    run_label_dry_run(spec, pairs_path, console)
    batch = run_label(spec, pairs_path, tmp_path / "out" / "labels.npz", console)
    server.faults.append(("status", 500))  # an error path too
    run_label(spec, pairs_path, tmp_path / "out" / "labels2.npz", console)
    assert not np.isnan(PairSet.load(tmp_path / "out" / "labels.npz").label).any()
    assert batch.counts.requests == 3 and server.authorization[0] == f"Bearer {KEY}"
    written = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert any(p.name.startswith("replies.sqlite") for p in written)
    for path in written:
        assert KEY.encode() not in path.read_bytes(), f"API key written to {path}"
    assert KEY not in console.export_text()


CHILD = """
import sys
from lapp_cli.labels import make_labeller
from lapp_cli.pairs import PairSet
from lapp_cli.validate import load_task
spec = load_task(sys.argv[1])
spec.llm = spec.llm.model_copy(update={"labeller": "openai/test-model", "api_base": sys.argv[2],
                                       "api_key_env": sys.argv[5], "cache": sys.argv[3], "concurrency": 1,
                                       "price_input_per_mtok": 0.15, "price_output_per_mtok": 0.6})
make_labeller(spec).label(PairSet.load(sys.argv[4]))
"""


@pytest.mark.integration
def test_replies_paid_before_a_crash_are_not_paid_again(spec: TaskSpec, tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys

    from lapp_cli.labels.cache import ReplyCache

    pairs = random_pairs(30)  # 6 prompts
    path = pairs.save(tmp_path / "pairs.npz")
    with LoopbackServer(latency=0.3) as slow:
        child = subprocess.Popen([sys.executable, "-c", CHILD, str(TASKS / "plane.toml"), slow.url,
                                  spec.llm.cache, str(path), KEY_ENV], env={**os.environ, KEY_ENV: KEY})
        deadline = time.monotonic() + 60
        while len(slow.requests) < 4 and time.monotonic() < deadline and child.poll() is None:
            time.sleep(0.02)
        child.send_signal(signal.SIGKILL)  # no chance to clean up
        child.wait()
        assert len(slow.requests) >= 4, "the child did not get going"
        kept = len(ReplyCache(spec.llm.cache))
        assert kept >= 2 * 15 and kept % 15 == 0  # whole prompts, nothing half-written
        before = len(slow.requests)
        spec.llm = spec.llm.model_copy(update={"api_base": slow.url})
        batch = make_labeller(spec).label(pairs)
        assert len(slow.requests) - before == 6 - kept // 15
        assert batch.counts.cache_hits == kept and not np.isnan(batch.label).any()
