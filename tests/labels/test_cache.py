"""The reply cache (SQLite) under concurrent writers and openers."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit


def test_two_processes_write_one_label_cache_at_once_without_losing_a_reply(tmp_path: Path) -> None:
    writer = textwrap.dedent(f"""
        import sys
        from lapp_cli.labels.cache import CachedReply, ReplyCache
        cache = ReplyCache({str(tmp_path / 'cache')!r})
        for i in range(300):
            msg = [{{"role": "user", "content": f"{{sys.argv[1]}} prompt {{i}}"}}]
            cache.put("m", msg, {{0: CachedReply(f"{{sys.argv[1]}}-{{i}}", 10, 2, 0.001)}})
        cache.close()
        """)
    procs = [subprocess.Popen([sys.executable, "-c", writer, name]) for name in ("a", "b")]
    assert [p.wait(timeout=120) for p in procs] == [0, 0]
    from lapp_cli.labels.cache import ReplyCache

    cache = ReplyCache(tmp_path / "cache")
    assert len(cache) == 600
    for name in ("a", "b"):
        for i in (0, 150, 299):
            got = cache.get("m", [{"role": "user", "content": f"{name} prompt {i}"}], [0])
            assert got[0].content == f"{name}-{i}"
    cache.close()


def _open_and_write(folder: Path, n: int, start: threading.Barrier, failures: list[str]) -> None:
    from lapp_cli.labels.cache import CachedReply, ReplyCache

    start.wait()
    try:
        cache = ReplyCache(folder)
        cache.put("m", [{"role": "user", "content": str(n)}], {0: CachedReply(str(n), 1, 1, 0.0)})
        cache.close()
    except Exception as exc:
        failures.append(str(exc))


def test_many_openers_of_a_new_label_cache_wait_for_each_other_instead_of_calling_it_damaged(
        tmp_path: Path) -> None:
    # SQLite answers some first-open races (the switch to WAL, two readers upgrading) with SQLITE_BUSY at once;
    # six connections opening one new file, round after round, meet that race within a few dozen rounds
    from lapp_cli.labels.cache import ReplyCache

    for round_ in range(150):
        folder, start, failures = tmp_path / f"cache{round_}", threading.Barrier(6), []
        threads = [threading.Thread(target=_open_and_write, args=(folder, n, start, failures)) for n in range(6)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert failures == [], f"round {round_}: {failures[0]}"
        cache = ReplyCache(folder)
        assert len(cache) == 6
        cache.close()
