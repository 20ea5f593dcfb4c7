"""A persistent reply cache: every paid answer is kept, so a rerun or a resumed run never pays twice.

One SQLite file (``replies.sqlite`` in the cache folder).  Each reply is a row keyed by the SHA-256 of
(model, messages, sample index); it is committed as soon as it arrives, and SQLite's journal makes each
commit atomic, so a crash loses at most the requests still in flight.  Rows hold the reply text, its
share of the call's tokens and cost, and nothing else: no request headers, no API key.

A cache folder may be shared or damaged: a path that is a file, or a ``replies.sqlite`` that is not a
sound SQLite database, is one ``SpecError`` naming the path and ``llm.cache`` when the cache is opened,
before any request is paid for.
"""

from __future__ import annotations

import hashlib
import json
import random
import sqlite3
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from lapp_cli.io import check_writable
from lapp_cli.spec.errors import SpecError

FILE_NAME = "replies.sqlite"
LOCK_TIMEOUT_S = 30.0


def _is_contention(exc: sqlite3.OperationalError) -> bool:
    text = str(exc).lower()
    return "locked" in text or "busy" in text


def cache_key(model: str, messages: Sequence[Mapping[str, str]], sample: int) -> str:
    blob = json.dumps({"model": model, "messages": list(messages), "sample": sample},
                      sort_keys=True, ensure_ascii=False)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


@dataclass(frozen=True)
class CachedReply:
    content: str
    prompt_tokens: int
    completion_tokens: int
    cost_usd: float | None


class ReplyCache:
    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder).expanduser()
        self.path = self.folder / FILE_NAME
        self._lock = threading.Lock()
        check_writable(self.folder, "llm.cache", directory=True)  # a file in the way is one clear line
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SpecError(self.folder, "llm.cache", f"cannot create the cache folder ({exc.strerror})") from None
        if self.path.exists() and not self.path.is_file():
            raise SpecError(self.path, "llm.cache", "is not a file; expected the SQLite reply cache")
        self._db = self._open()

    def _open(self) -> sqlite3.Connection:
        # Two processes opening a new cache at once can meet SQLITE_BUSY that SQLite returns at once instead
        # of waiting (switching to WAL, or two readers both upgrading to write): that is contention, not
        # damage, so the whole opening sequence is retried until the lock timeout.
        deadline = time.monotonic() + LOCK_TIMEOUT_S
        while True:
            try:
                return self._try_open()
            except sqlite3.OperationalError as exc:
                if not _is_contention(exc) or time.monotonic() > deadline:
                    raise self._damaged(exc) from None
            except (sqlite3.Error, OSError) as exc:
                raise self._damaged(exc) from None
            time.sleep(random.uniform(0.01, 0.05))

    def _try_open(self) -> sqlite3.Connection:
        db = sqlite3.connect(self.path, timeout=LOCK_TIMEOUT_S, check_same_thread=False, isolation_level=None)
        try:
            if db.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
                db.execute("PRAGMA journal_mode=WAL")
            db.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable across a process crash
            db.execute("CREATE TABLE IF NOT EXISTS replies (key TEXT PRIMARY KEY, model TEXT, sample INTEGER, "
                       "content TEXT, prompt_tokens INTEGER, completion_tokens INTEGER, cost_usd REAL, "
                       "created REAL)")
            # a truncated file can open and still fail on the first read: check every page now
            verdict = db.execute("PRAGMA quick_check").fetchone()
            columns = [row[1] for row in db.execute("PRAGMA table_info(replies)")]
        except BaseException:
            db.close()
            raise
        if verdict is None or verdict[0] != "ok" or columns[:4] != ["key", "model", "sample", "content"]:
            db.close()
            raise SpecError(self.path, "llm.cache", "the reply cache is damaged (SQLite quick_check failed or "
                            "another table layout); move it away or point llm.cache at another folder")
        return db

    def _damaged(self, exc: BaseException) -> SpecError:
        return SpecError(self.path, "llm.cache", f"cannot open the reply cache: damaged or not SQLite "
                         f"({type(exc).__name__}: {exc}); move it away or point llm.cache at another folder")

    def get(self, model: str, messages: Sequence[Mapping[str, str]], samples: Sequence[int]
            ) -> dict[int, CachedReply]:
        keys = {cache_key(model, messages, i): i for i in samples}
        if not keys:
            return {}
        marks = ",".join("?" * len(keys))
        with self._lock:
            rows = self._db.execute(f"SELECT key, content, prompt_tokens, completion_tokens, cost_usd FROM replies "
                                    f"WHERE key IN ({marks})", list(keys)).fetchall()
        return {keys[k]: CachedReply(c, int(p), int(o), cost) for k, c, p, o, cost in rows}

    def put(self, model: str, messages: Sequence[Mapping[str, str]], replies: Mapping[int, CachedReply]) -> None:
        rows = [(cache_key(model, messages, i), model, i, r.content, r.prompt_tokens, r.completion_tokens,
                 r.cost_usd, time.time()) for i, r in replies.items()]
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.executemany("INSERT OR REPLACE INTO replies VALUES (?, ?, ?, ?, ?, ?, ?, ?)", rows)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise

    def __len__(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM replies").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()
