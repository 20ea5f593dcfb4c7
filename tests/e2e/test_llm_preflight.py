"""What an LLM labeller is checked for before any work: its API key (the provider's variable, as litellm names
it, or the one ``llm.api_key_env`` names) and the budget cap against the bill the schedule is expected to run
up.  Real CLI calls (a subprocess or the entry point in this process) in a scratch folder, litellm over a
loopback socket, MuJoCo rollouts for the bills."""

from __future__ import annotations

import io
import os
import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from lapp_cli.labels.commands import estimate_bill, rollout_pairs, run_label_dry_run
from lapp_cli.labels.loopback import LoopbackServer
from lapp_cli.pairs import PairSet
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task
from tests.conftest import LAPP, SMALL, TASKS
from tests.conftest import lapp_in_process as lapp
from tests.e2e.conftest import error_line_without

PLANE = str(TASKS / "plane.toml")
KEY_ENV = "LAPP_PREFLIGHT_KEY"
KEY = "sk-lapp-preflight-SECRET-5b1e0d"
UNSET = "LAPP_PREFLIGHT_NEVER_SET"
NAMES = ("command", "base_lin_vel", "base_ang_vel", "base_height", "base_rpy", "feet_contacts",
         "projected_gravity", "feet_slip_speed")


def saved_pairs(path: Path, n: int = 10) -> Path:
    rng = np.random.default_rng(0)
    go2 = schema_for("go2")
    segs = {name: rng.normal(0, 0.3, (n, 2, 24, *go2.describe(name).shape)) for name in NAMES}
    segs["feet_contacts"] = (segs["feet_contacts"] > 0).astype(float)
    segs["projected_gravity"][..., 2] = -1.0
    return PairSet.new(segs, pair_id=np.arange(n), meta={"dt": 0.02, "task": "plane"}).save(path)


def no_keys_env(tmp_path: Path, **extra: str) -> dict[str, str]:
    """This environment without any provider key, HOME in the scratch folder (so a cache made is seen)."""
    env = {k: v for k, v in os.environ.items() if k not in ("OPENAI_API_KEY", KEY_ENV, UNSET)}
    return {**env, "HOME": str(tmp_path), "COLUMNS": "250", **extra}


def one_error_line(err: str, *needles: str) -> str:
    return error_line_without(err, KEY, *needles)


def sets(*items: str) -> list[str]:
    return [arg for item in items for arg in ("--set", item)]


# --- A. the key is checked before any rollout, and no run folder is left -----------------------------------


@pytest.mark.e2e
def test_train_without_the_providers_key_exits_2_at_once_and_leaves_no_run_folder(tmp_path: Path) -> None:
    start = time.monotonic()
    proc = subprocess.run([LAPP, "train", "plane", "--llm", "openai/gpt-4o-mini"], cwd=tmp_path, text=True,
                          capture_output=True, env=no_keys_env(tmp_path), timeout=180)
    elapsed = time.monotonic() - start
    assert proc.returncode == 2, proc.stdout + proc.stderr
    line = one_error_line(proc.stderr, "OPENAI_API_KEY", "llm.api_key_env", "not set")
    assert line.startswith("error: --llm: llm.labeller: "), line  # the flag that set the model, as other flags
    assert "initial rollout" not in proc.stdout and "run directory" not in proc.stdout, proc.stdout
    assert elapsed < 60, f"{elapsed:.0f} s: the check must come before any rollout ({line})"
    assert not (tmp_path / "runs").exists() and not (tmp_path / ".cache" / "lapp").exists()


@pytest.mark.e2e
def test_train_with_api_key_env_naming_an_unset_or_empty_variable_exits_2(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(UNSET, raising=False)
    monkeypatch.setenv("OPENAI_API_KEY", KEY)  # the provider's own variable does not stand in for the named one
    for value in (None, ""):
        if value is not None:
            monkeypatch.setenv(UNSET, value)
        code, _, err = lapp(monkeypatch, capsys, "train", PLANE, "--llm", "openai/gpt-4o-mini",
                            *sets(*SMALL, f"llm.api_key_env='{UNSET}'"))
        assert code == 2
        one_error_line(err, UNSET, "llm.api_key_env", "not set")
        assert not (tmp_path / "runs").exists()


@pytest.mark.e2e
def test_label_without_the_key_exits_2_before_a_request_even_for_a_local_openai_server(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    # litellm's openai provider sends nothing without a key, even to 127.0.0.1: it fails each request with
    # "Missing credentials" (HTTP 500), so the run would only fail later
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    pairs, out = saved_pairs(tmp_path / "pairs.npz"), tmp_path / "labels.npz"
    with LoopbackServer() as server:
        code, _, err = lapp(monkeypatch, capsys, "label", PLANE, "--segments", str(pairs), "--out", str(out),
                            "--llm", "openai/test-model", *sets(f"llm.api_base={server.url!r}", "llm.retries=0"))
        assert code == 2 and server.requests == []
    one_error_line(err, "OPENAI_API_KEY", "llm.api_key_env", "local server")
    assert not out.exists() and not (tmp_path / ".cache" / "lapp").exists()
    # the dry run sends nothing, so it needs no key
    code, stdout, _ = lapp(monkeypatch, capsys, "label", PLANE, "--segments", str(pairs), "--dry-run",
                           "--llm", "openai/gpt-4o-mini")
    assert code == 0 and "cost of the run" in stdout


@pytest.mark.e2e
def test_a_set_key_passes_the_check_and_is_what_reaches_the_server(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    pairs = saved_pairs(tmp_path / "pairs.npz")
    with LoopbackServer() as server:
        common = ("--segments", str(pairs), *sets(f"llm.api_base={server.url!r}", "llm.samples=1",
                                                   f"llm.cache={str(tmp_path / 'cache')!r}"))
        monkeypatch.setenv("OPENAI_API_KEY", KEY)  # the provider's variable, no llm.api_key_env
        code, _, err = lapp(monkeypatch, capsys, "label", PLANE, "--out", str(tmp_path / "a.npz"),
                            "--llm", "openai/test-model", *common)
        assert code == 0, err
        assert server.authorization and set(server.authorization) == {f"Bearer {KEY}"}
        # a provider that needs no key (a local vLLM server) is not held back either
        monkeypatch.delenv("OPENAI_API_KEY")
        code, _, err = lapp(monkeypatch, capsys, "label", PLANE, "--out", str(tmp_path / "b.npz"),
                            "--llm", "hosted_vllm/test-model", *common)
        assert code == 0, err
    assert (tmp_path / "a.npz").is_file() and (tmp_path / "b.npz").is_file()


# --- B. the budget cap said in words ------------------------------------------------------------------------


def dry_run_text(overrides: list[str], pairs: Path) -> str:
    out = Console(file=io.StringIO(), record=True, width=400)
    run_label_dry_run(load_task(PLANE, overrides), pairs, out)
    return " ".join(out.export_text().split())


@pytest.mark.unit
def test_the_dry_run_says_where_labelling_stops_at_the_cap_and_what_follows(tmp_path: Path) -> None:
    pairs = saved_pairs(tmp_path / "pairs.npz")
    llm = ["llm.labeller='openai/gpt-4o-mini'"]
    over = dry_run_text([*llm, "llm.max_cost_usd=3.0"], pairs)
    found = re.search(r"at the cap │ labelling stops about (\d+) of 40 prompts into round (\d+) of 100 "
                      r"\(at iteration (\d+) of 2000\), then training goes on to iteration 2000 without new labels "
                      r"\(llm.on_budget = 'continue'\); llm.max_cost_usd = (\d+) covers the whole schedule even "
                      r"at most", over)
    assert found, over
    sent, round_, iteration, need = map(int, found.groups())
    assert iteration == 20 * round_ and 0 <= sent < 40 and 30 < round_ < 100
    assert "writes a checkpoint and stops (llm.on_budget = 'stop')" in dry_run_text(
        [*llm, "llm.max_cost_usd=3.0", "llm.on_budget='stop'"], pairs)
    assert "at the cap │ the whole schedule fits, even at most" in dry_run_text(llm, pairs)  # plane's own cap
    assert need <= load_task(PLANE).llm.max_cost_usd
    # the scripted teacher is free: the words are about an LLM at the reference model's prices
    assert "at the cap │ with an LLM labeller at these prices: labelling stops" in dry_run_text(
        ["llm.max_cost_usd=3.0"], pairs)


@pytest.mark.e2e
def test_label_at_the_cap_with_on_budget_stop_writes_what_it_has_and_exits_3(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv(KEY_ENV, KEY)
    pairs, out = saved_pairs(tmp_path / "pairs.npz"), tmp_path / "labels.npz"  # 2 prompts of 5 pairs
    llm = ["llm.labeller='openai/test-model'", "llm.price_input_per_mtok=1.0", "llm.price_output_per_mtok=1.0",
           "llm.samples=1", "llm.concurrency=1", f"llm.api_key_env='{KEY_ENV}'"]
    worst = estimate_bill(load_task(PLANE, llm), PairSet.load(pairs))["prompt_cost_max"]
    billed = 4000 + 15  # what the server bills each request, in tokens at $1 per million
    cap = worst + 0.5 * billed / 1e6  # the first prompt fits; after paying it, the second does not
    with LoopbackServer(usage_prompt_tokens=4000, usage_completion_tokens_per_choice=15) as server:
        code, stdout, err = lapp(monkeypatch, capsys, "label", PLANE, "--segments", str(pairs), "--out", str(out),
                                 *sets(*llm, f"llm.api_base={server.url!r}", f"llm.max_cost_usd={cap!r}",
                                       "llm.on_budget='stop'", f"llm.cache={str(tmp_path / 'cache')!r}"))
        assert code == 3, err
        assert len(server.requests) == 1
    assert "budget cap" in stdout and "stopping" in stdout
    assert int(PairSet.load(out).labelled.sum()) > 0


def train_at_the_cap(tmp_path: Path, on_budget: str) -> tuple[subprocess.CompletedProcess[str], int, Path]:
    """A small run of an LLM priced by litellm (a loopback server billing each prompt its expected cost), with
    a cap that the dry-run bill says is reached at the prompt of relabel round 2 (of 3): the run's output,
    the requests the server saw, the run folder root."""
    import torch

    torch.set_num_threads(1)
    overrides = [*SMALL, "llm.labeller='openai/gpt-4o-mini'", "llm.samples=3", f"llm.api_key_env='{KEY_ENV}'"]
    bill = estimate_bill(load_task(PLANE, overrides), rollout_pairs(load_task(PLANE, overrides), 5))
    assert bill["round_prompts"] == [5, 1, 1, 1]  # 24 initial pairs, then 4 a round
    expected, worst = bill["prompt_cost_expected"], bill["prompt_cost_max"]
    cap = worst + 5.5 * expected  # prompts 0-5 fit (5 spent + the next one's worst case), prompt 6 does not
    runs = tmp_path / on_budget / "runs"
    with LoopbackServer(usage_prompt_tokens=bill["tokens_per_prompt"],
                        usage_completion_tokens_per_choice=bill["reply_tokens"]) as server:
        args = [LAPP, "train", PLANE, "--run-dir", str(runs), *sets(
            *overrides, f"llm.api_base={server.url!r}", f"llm.max_cost_usd={cap!r}", f"llm.on_budget='{on_budget}'",
            f"llm.cache={str(tmp_path / on_budget / 'cache')!r}")]
        proc = subprocess.run(args, cwd=tmp_path, text=True, capture_output=True, timeout=600,
                              env=no_keys_env(tmp_path, **{KEY_ENV: KEY}))
        requests = len(server.requests)
    return proc, requests, runs


@pytest.mark.e2e
def test_train_warns_at_start_where_the_cap_stops_labelling_and_then_trains_on(tmp_path: Path) -> None:
    proc, requests, _ = train_at_the_cap(tmp_path, "continue")
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    warnings = [i for i, line in enumerate(lines) if line.startswith("warning: expected LLM bill")]
    assert len(warnings) == 1 and warnings[0] < min(i for i, line in enumerate(lines)
                                                     if line.startswith("run directory"))
    warning = lines[warnings[0]]
    assert "over the cap llm.max_cost_usd = $" in warning and "(openai/gpt-4o-mini, 8 prompts)" in warning
    assert ("labelling stops about 0 of 1 prompts into round 2 of 3 (at iteration 4 of 6), then training goes on "
            "to iteration 6 without new labels (llm.on_budget = 'continue')") in warning
    assert requests == 5 + 1  # as the warning said: the initial prompts and round 1's, nothing after
    assert "LLM budget cap reached" in proc.stdout and "done:" in proc.stdout


@pytest.mark.e2e
def test_on_budget_stop_checkpoints_and_stops_where_the_warning_said(tmp_path: Path) -> None:
    proc, requests, runs = train_at_the_cap(tmp_path, "stop")
    assert "writes a checkpoint and stops (llm.on_budget = 'stop')" in proc.stdout
    assert proc.returncode == 1 and requests == 5 + 1
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    (error,) = [line for line in proc.stdout.splitlines() if line.startswith("error: ")]  # lapp train's console
    assert "llm.max_cost_usd" in error and "llm.on_budget = 'stop'" in error
    (run,) = runs.glob("plane/*")
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000002", "000004"]  # 4 after round 2
    assert f"lapp train --resume {run}" in proc.stdout
