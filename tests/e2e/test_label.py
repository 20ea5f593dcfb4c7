"""How `lapp label` and `lapp fit` fail: through the real CLI entry point (in-process, so a traceback is an
exception here) against the loopback OpenAI-compatible server over a real socket.

Every bad input is one line on stderr naming the file (or setting) and exit 2; a labelling that produced
nothing usable exits 1 and writes nothing; no message ever holds the API key."""

from __future__ import annotations

import io
import json
import re
import shutil
import threading
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from lapp_cli.labels import make_labeller
from lapp_cli.labels.cache import FILE_NAME, CachedReply, ReplyCache
from lapp_cli.labels.loopback import LoopbackServer
from lapp_cli.pairs import PairSet
from lapp_cli.predictor.synthetic import labelled_pairs
from lapp_cli.prompts import count_tokens
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task
from tests.conftest import ROOT
from tests.conftest import lapp_in_process as lapp
from tests.e2e.conftest import error_line_without

GO2_STATE = schema_for("go2")  # the legged family's state schema, as the Go2 has it
TASK = str(ROOT / "tasks" / "plane.toml")
KEY_ENV = "LAPP_FAILURES_KEY"
KEY = "sk-lapp-failures-SECRET-81d0c3"
NAMES = ("command", "base_lin_vel", "base_ang_vel", "base_height", "base_rpy", "feet_contacts",
         "projected_gravity", "feet_slip_speed")
FIT_SMALL = ["preference.layers=1", "preference.embed_dim=16", "preference.heads=2", "preference.ensemble_size=2",
             "preference.keep=1", "preference.n_min=1", "preference.n_max=2"]


def random_pairs(n: int, seed: int = 0) -> PairSet:
    rng = np.random.default_rng(seed)
    segs = {name: rng.normal(0, 0.3, (n, 2, 24, *GO2_STATE.describe(name).shape)) for name in NAMES}
    segs["feet_contacts"] = (segs["feet_contacts"] > 0).astype(float)
    segs["projected_gravity"][..., 2] = -1.0
    return PairSet.new(segs, pair_id=np.arange(2000 + seed, 2000 + seed + n), meta={"dt": 0.02, "task": "plane"})


def llm_sets(url: str, cache: Path, **extra: object) -> list[str]:
    values: dict[str, object] = {"labeller": "openai/test-model", "api_base": url, "api_key_env": KEY_ENV,
                                 "cache": str(cache), "price_input_per_mtok": 0.15, "price_output_per_mtok": 0.6,
                                 "timeout_s": 5.0, "retries": 1, "backoff_initial_s": 0.01, "backoff_max_s": 0.05,
                                 **extra}
    sets = []
    for key, value in values.items():
        if value is None:
            continue
        sets += ["--set", f"llm.{key}={json.dumps(value)}"]
    return sets


def one_error_line(err: str, *needles: str) -> str:
    return error_line_without(err, KEY, *needles)


@pytest.fixture
def server(monkeypatch: pytest.MonkeyPatch) -> Iterator[LoopbackServer]:
    monkeypatch.setenv(KEY_ENV, KEY)
    with LoopbackServer() as s:
        yield s


@pytest.fixture
def pairs_file(tmp_path: Path) -> Path:
    return random_pairs(12).save(tmp_path / "pairs.npz")  # 3 prompts of 5, 5, 2 pairs


# --- 1. nothing usable: exit 1, say why, write nothing ---------------------------------------------------


@pytest.mark.e2e
def test_every_request_failing_exits_1_and_writes_nothing(server: LoopbackServer, pairs_file: Path,
                                                          tmp_path: Path, monkeypatch, capsys) -> None:
    server.faults.extend([("status", 500)] * 6)  # 3 prompts x (1 try + 1 retry)
    out = tmp_path / "labels.npz"
    code, stdout, err = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(pairs_file), "--out", str(out),
                             *llm_sets(server.url, tmp_path / "cache"))
    assert code == 1 and not out.exists()
    one_error_line(err, "no usable label", "3 prompt(s) failed", "3 request error(s)",
                   "InternalServerError, HTTP 500", "nothing written")
    assert "failed after 1 retry" in stdout and KEY not in stdout
    assert len(server.requests) == 6


@pytest.mark.e2e
def test_every_reply_unreadable_exits_1(pairs_file: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setenv(KEY_ENV, KEY)
    out = tmp_path / "labels.npz"
    with LoopbackServer(answer=lambda n, i: "I cannot compare robots.") as chatty:
        code, _, err = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(pairs_file), "--out", str(out),
                            *llm_sets(chatty.url, tmp_path / "cache"))
    assert code == 1 and not out.exists()
    one_error_line(err, "no usable label for any of 12 pairs", "45 of 45 replies unreadable")


# --- 2. the budget cap trips on spend, not on reservations ----------------------------------------------


@pytest.mark.integration
def test_budget_spends_close_to_the_cap_with_many_requests_in_flight(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(KEY_ENV, KEY)
    pairs = random_pairs(100)  # 20 prompts
    spec = load_task(TASK)
    with LoopbackServer() as server:
        spec.llm = spec.llm.model_copy(update={
            "labeller": "openai/test-model", "api_base": server.url, "api_key_env": KEY_ENV,
            "cache": str(tmp_path / "cache"), "price_input_per_mtok": 0.15, "price_output_per_mtok": 0.6,
            "samples": 2, "use_n": True, "concurrency": 8, "retries": 0})
        labeller = make_labeller(spec)
        counted = [count_tokens(labeller.model, p.messages) for p in labeller.builder.prompts(pairs)]
        worst = [labeller.pricing.estimate(c, 2, 64, True) for c in counted]
        # each request is billed about a quarter of its worst-case estimate, as when replies are short
        server.usage = (min(counted) // 4, 8)
        real = labeller.pricing.cost(*server.usage) + labeller.pricing.cost(0, server.usage[1])
        assert 3.5 * real < min(worst)  # precondition: reservations are far above what is spent
        cap = 3 * max(worst)  # 3 reservations at once (fewer than the 8 in flight) but ~12 billed requests
        assert 20 * real > cap  # precondition: the 20 prompts cost more than the cap
        labeller.budget.cap = cap
        batch = labeller.label(pairs)
    assert batch.budget_hit and batch.counts.budget_skipped > 0
    assert labeller.spent_usd <= cap and batch.cost_usd is not None and batch.cost_usd <= cap
    assert labeller.spent_usd > 0.5 * cap, f"spent {labeller.spent_usd:.6f} of a {cap:.6f} cap"
    assert batch.counts.requests == len(server.requests) > 3


# --- 3. unknown prices are unknown, also for replies from the cache -------------------------------------


@pytest.mark.e2e
def test_unknown_prices_say_unknown_in_the_output_and_the_file(server: LoopbackServer, pairs_file: Path,
                                                               tmp_path: Path, monkeypatch, capsys) -> None:
    sets = llm_sets(server.url, tmp_path / "cache", price_input_per_mtok=None, price_output_per_mtok=None)
    for name in ("first.npz", "again.npz"):  # the second run is served from the cache
        code, stdout, _ = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(pairs_file),
                               "--out", str(tmp_path / name), *sets)
        assert code == 0
        assert "$0.0000" not in stdout and "unknown" in stdout
        assert PairSet.load(tmp_path / name).meta["labels"]["cost_usd"] is None
    assert len(server.requests) == 3


# --- 4. truthful retry counts and label counts ----------------------------------------------------------


@pytest.mark.integration
def test_a_rejected_request_is_not_reported_as_retried(server: LoopbackServer, tmp_path: Path) -> None:
    spec = load_task(TASK)
    spec.llm = spec.llm.model_copy(update={"labeller": "openai/test-model", "api_base": server.url,
                                           "api_key_env": KEY_ENV, "cache": str(tmp_path / "cache"),
                                           "price_input_per_mtok": 0.15, "price_output_per_mtok": 0.6,
                                           "retries": 5, "backoff_initial_s": 0.01})
    server.faults.append(("status", 400))
    batch = make_labeller(spec).label(random_pairs(5))
    assert len(server.requests) == 1 and batch.counts.retries == 0 and batch.counts.request_errors == 1
    note = next(n for n in batch.notes if "request(s) failed" in n)
    assert "without a retry" in note and "5 retries" not in note and "HTTP 400" in note


@pytest.mark.e2e
def test_dropped_pairs_are_not_counted_as_labels(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.setenv(KEY_ENV, KEY)
    pairs_file = random_pairs(10).save(tmp_path / "pairs.npz")

    def answer(n_pairs: int, choice: int) -> list[int] | str:
        return [3] * n_pairs  # every pair incomparable ...

    with LoopbackServer(answer=answer) as server:
        server.faults.append(("reply", "[0, 1, 0, 1, 2]"))  # ... except the first prompt
        code, stdout, _ = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(pairs_file),
                               "--out", str(tmp_path / "labels.npz"), *llm_sets(server.url, tmp_path / "c",
                                                                                 concurrency=1))
    assert code == 0
    assert "5 usable labels, 5 dropped" in stdout
    assert re.search(r"usable labels / dropped pairs\W+5 / 5", stdout)
    assert re.search(r"label 3 \(incomparable\), dropped\W+5", stdout)
    assert int(PairSet.load(tmp_path / "labels.npz").labelled.sum()) == 5


# --- 5. missing or rejected credentials, unknown model: one line, exit 2 --------------------------------


@pytest.mark.e2e
@pytest.mark.parametrize(("status", "needle"), [(401, "llm.api_key_env"), (403, "llm.api_key_env"),
                                                (404, "llm.labeller")])
def test_rejected_key_or_unknown_model_is_one_line_exit_2(status: int, needle: str, server: LoopbackServer,
                                                          pairs_file: Path, tmp_path: Path, monkeypatch,
                                                          capsys) -> None:
    server.faults.extend([("status", status, {})] * 3)
    code, stdout, err = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(pairs_file),
                             "--out", str(tmp_path / "labels.npz"), *llm_sets(server.url, tmp_path / "cache"))
    assert code == 2 and not (tmp_path / "labels.npz").exists()
    one_error_line(err, needle, f"HTTP {status}")
    assert KEY not in stdout


@pytest.mark.e2e
def test_an_unset_key_variable_is_one_line_exit_2(server: LoopbackServer, pairs_file: Path, tmp_path: Path,
                                                  monkeypatch, capsys) -> None:
    monkeypatch.delenv(KEY_ENV)
    code, _, err = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(pairs_file),
                        "--out", str(tmp_path / "labels.npz"), *llm_sets(server.url, tmp_path / "cache"))
    assert code == 2 and server.requests == []
    one_error_line(err, "llm.api_key_env", KEY_ENV, "not set")


# --- 6. a damaged reply cache ---------------------------------------------------------------------------


def _damaged_caches(tmp_path: Path) -> dict[str, Path]:
    good = tmp_path / "good"
    cache = ReplyCache(good)
    cache.put("m", [{"role": "user", "content": "x" * 4000}], {i: CachedReply("[0]" * 500, 1, 1, None)
                                                             for i in range(300)})
    cache.close()
    data = (good / FILE_NAME).read_bytes()
    cases = {"garbage": np.random.default_rng(0).bytes(20000), "truncated": data[: len(data) // 2],
             "header only": data[:100]}
    out = {}
    for name, blob in cases.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / FILE_NAME).write_bytes(blob)
        out[name] = tmp_path / name
    (tmp_path / "a file").write_text("not a folder")
    out["a file"] = tmp_path / "a file"
    return out


@pytest.mark.e2e
def test_a_damaged_cache_is_one_line_naming_it_and_llm_cache(server: LoopbackServer, pairs_file: Path,
                                                             tmp_path: Path, monkeypatch, capsys) -> None:
    for name, cache in _damaged_caches(tmp_path).items():
        code, _, err = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(pairs_file),
                            "--out", str(tmp_path / "labels.npz"), *llm_sets(server.url, cache))
        assert code == 2, name
        one_error_line(err, str(cache), "llm.cache")
    assert server.requests == []  # found before anything was sent


# --- 7. damaged pairs files: label, label --dry-run, fit ------------------------------------------------


def _bad_pairs_files(folder: Path) -> dict[str, Path]:
    good = labelled_pairs(6, steps=8, seed=1).save(folder / "good.npz")
    data = good.read_bytes()
    files: dict[str, bytes] = {"empty": b"", "truncated": data[: len(data) // 3], "garbage": b"\x89garbage" * 99}
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files}

    def npz(**changes: object) -> bytes:
        buf = io.BytesIO()
        np.savez(buf, **{k: v for k, v in {**arrays, **changes}.items() if v is not None}, allow_pickle=True)
        return buf.getvalue()

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("readme.txt", "not arrays")
    files["zip of other members"] = buf.getvalue()
    files["no votes"] = npz(votes=None)
    files["int labels"] = npz(label=np.zeros(6, dtype=np.int64))
    files["float votes"] = npz(votes=np.zeros((6, 4), dtype=np.float32))
    files["votes (P, 3)"] = npz(votes=np.zeros((6, 3), dtype=np.int32))
    files["text segments"] = npz(**{"seg.base_height": np.full((6, 2, 8, 1), "x")})
    files["pickled objects"] = npz(pair_id=np.array([object()] * 6, dtype=object))
    files["meta not json"] = npz(meta=np.array("{not json"))
    files["meta a list"] = npz(meta=np.array("[1, 2]"))
    buf = io.BytesIO()
    np.save(buf, np.zeros(3))
    files["a .npy"] = buf.getvalue()
    paths = {}
    for i, (name, blob) in enumerate(files.items()):
        paths[name] = folder / f"bad{i}.npz"
        paths[name].write_bytes(blob)
    return paths


@pytest.mark.e2e
@pytest.mark.parametrize("command", ["label", "dry-run", "fit"])
def test_damaged_pairs_files_are_one_line_exit_2(command: str, tmp_path: Path, monkeypatch, capsys) -> None:
    for name, path in _bad_pairs_files(tmp_path).items():
        args = {"label": ["label", TASK, "--segments", str(path), "--out", str(tmp_path / "out.npz")],
                "dry-run": ["label", TASK, "--dry-run", "--segments", str(path)],
                "fit": ["fit", "--task", TASK, "--labels", str(path), "--out", str(tmp_path / "fitted")]}[command]
        code, _, err = lapp(monkeypatch, capsys, *args)
        assert code == 2, (name, err)
        assert "allow_pickle" not in one_error_line(err, str(path))  # never advice to unpickle it
    assert not (tmp_path / "out.npz").exists() and not (tmp_path / "fitted").exists()


# --- 8. output paths checked before the work, and a failed write after paying --------------------------


@pytest.mark.e2e
def test_unwritable_outputs_fail_before_any_work(server: LoopbackServer, pairs_file: Path, tmp_path: Path,
                                                 monkeypatch, capsys) -> None:
    blocker = tmp_path / "blocker"
    blocker.write_text("a file where a folder is needed")
    code, _, err = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(pairs_file),
                        "--out", str(blocker / "labels.npz"), *llm_sets(server.url, tmp_path / "cache"))
    assert code == 2 and server.requests == []  # nothing paid for
    one_error_line(err, str(blocker / "labels.npz"), "--out")

    start = time.monotonic()
    code, _, err = lapp(monkeypatch, capsys, "label", TASK, "--collect", "2", "--out", str(blocker / "p.npz"))
    assert code == 2 and time.monotonic() - start < 5.0  # no rollout first
    one_error_line(err, "--out", "is a file")

    labels = labelled_pairs(8, steps=8, seed=2).save(tmp_path / "labelled.npz")
    code, stdout, err = lapp(monkeypatch, capsys, "fit", "--task", TASK, "--labels", str(labels),
                             "--out", str(blocker), *[a for s in FIT_SMALL for a in ("--set", s)])
    assert code == 2 and "member" not in stdout  # refused before the fit started
    one_error_line(err, str(blocker), "--out")


@pytest.mark.e2e
def test_a_write_that_fails_after_paying_says_the_labels_are_cached(pairs_file: Path, tmp_path: Path,
                                                                    monkeypatch, capsys) -> None:
    monkeypatch.setenv(KEY_ENV, KEY)
    out_dir = tmp_path / "out"
    out_dir.mkdir()

    swapped = threading.Lock()

    def answer(n_pairs: int, choice: int) -> list[int]:
        with swapped:  # the server answers on several threads; replace the folder once
            if out_dir.is_dir():  # while the labels are being paid for, the output folder becomes a file
                shutil.rmtree(out_dir)
                out_dir.write_text("in the way")
        return [i % 2 for i in range(n_pairs)]

    with LoopbackServer(answer=answer) as server:
        sets = llm_sets(server.url, tmp_path / "cache")
        code, _, err = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(pairs_file),
                            "--out", str(out_dir / "labels.npz"), *sets)
        assert code == 2
        one_error_line(err, "--out", "labels are cached; rerun with a writable --out to get them at no cost")
        paid = len(server.requests)
        code, _, _ = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(pairs_file),
                          "--out", str(tmp_path / "labels.npz"), *sets)
        assert code == 0 and len(server.requests) == paid == 3
    assert PairSet.load(tmp_path / "labels.npz").labelled.all()


@pytest.mark.integration
def test_hostile_replies_in_a_batch_are_counted_not_fatal(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv(KEY_ENV, KEY)
    hostile = ["7" * 5000, "[0, 1\ud800, 0, 1, 0]", "[" * 5000 + "0" + "]" * 5000, "[0,\x00 1, 0, 1, 0]",
               "x" * 200_000]

    def answer(n_pairs: int, choice: int) -> list[int] | str:
        return hostile[choice] if choice < len(hostile) else [1] * n_pairs

    spec = load_task(TASK)
    with LoopbackServer(answer=answer) as server:
        spec.llm = spec.llm.model_copy(update={"labeller": "openai/test-model", "api_base": server.url,
                                               "api_key_env": KEY_ENV, "cache": str(tmp_path / "cache"),
                                               "price_input_per_mtok": 0.15, "price_output_per_mtok": 0.6})
        batch = make_labeller(spec).label(random_pairs(5))
        again = make_labeller(spec).label(random_pairs(5))  # and read back from the cache the same way
    for b in (batch, again):
        assert b.counts.errors == len(hostile) and b.counts.replies == 15 and (b.label == 1).all()


# --- 10. paths with brackets are printed as they are -----------------------------------------------------


@pytest.mark.e2e
def test_paths_with_brackets_are_printed_not_parsed_as_markup(tmp_path: Path, monkeypatch, capsys) -> None:
    weird = tmp_path / "in[/x]" / "[bold]pairs.npz"
    weird.parent.mkdir(parents=True)
    random_pairs(12).save(weird)
    out = tmp_path / "out[/y]" / "labels[red].npz"
    code, stdout, err = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(weird), "--out", str(out))
    assert code == 0 and out.is_file(), err
    assert str(out) in " ".join(stdout.split())

    code, stdout, err = lapp(monkeypatch, capsys, "fit", "--task", TASK, "--labels", str(out),
                             "--out", str(tmp_path / "fit[/z]"), *[a for s in FIT_SMALL for a in ("--set", s)])
    assert code == 0, err
    flat = " ".join(stdout.split())
    assert str(out) in flat and str(tmp_path / "fit[/z]") in flat

    code, _, err = lapp(monkeypatch, capsys, "label", TASK, "--segments", str(tmp_path / "no[/such]" / "f.npz"),
                        "--out", str(out))
    assert code == 2
    one_error_line(err, str(tmp_path / "no[/such]" / "f.npz"))
