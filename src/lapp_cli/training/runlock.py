"""One writer per run: an advisory lock file ``RUN/lock`` holding ``{"pid", "host", "since"}``.

The lock is an ``fcntl.flock`` on that file, so the kernel releases it when its process ends in any way
(exit, Ctrl-C, SIGKILL): a lock file left by a dead process is stale and is taken over, with a log line
naming the PID it came from.  A lock file naming a live process of this host is respected even without
the flock (a filesystem where flock does nothing).  The file is removed on a normal release.  A second writer
gets one SpecError naming the holder's PID and host (exit 2).
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from collections.abc import Callable
from pathlib import Path

from lapp_cli.spec.errors import SpecError


def _holder(raw: bytes) -> tuple[int, str] | None:
    """(pid, host) from a lock file's text; None for an empty or damaged one."""
    try:
        info = json.loads(raw.decode("utf-8"))
        return int(info["pid"]), str(info["host"])[:64]
    except (ValueError, KeyError, TypeError, UnicodeDecodeError, RecursionError):
        return None


def _describe(raw: bytes) -> str:
    holder = _holder(raw)
    return "an unknown process (the lock file is unreadable)" if holder is None else \
        f"PID {holder[0]} on host {holder[1]}"


def _alive_here(raw: bytes) -> bool:
    """The lock names a running process of this host (a filesystem without working flock still refuses)."""
    holder = _holder(raw)
    if holder is None or holder[1] != socket.gethostname() or holder[0] in (os.getpid(), 0) or holder[0] < 0:
        return False
    try:
        os.kill(holder[0], 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return not _zombie(holder[0])


def _zombie(pid: int) -> bool:
    """A killed writer nobody has reaped yet (a container without an init) still answers kill(pid, 0)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text(encoding="ascii", errors="replace")
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[:1] == ["Z"]


class RunLock:
    def __init__(self, path: str | Path, log: Callable[[str], None] = print) -> None:
        self.path = Path(path)
        self.log = log
        self._fd: int | None = None

    def acquire(self) -> RunLock:
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as exc:
                raise SpecError(self.path, None, f"cannot create the run's lock file ({exc.strerror})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                held = _alive_here(os.pread(fd, 4096, 0))
            except BlockingIOError:
                held = True
            if held:
                holder = _describe(os.pread(fd, 4096, 0))
                os.close(fd)
                raise SpecError(self.path.parent, None, f"the run is being written by {holder} (lock file "
                                f"{self.path}); wait for it to finish or stop it (if no such process runs, "
                                "delete the lock file)")
            # The holder may have released and removed the file between our open and flock: then we hold a
            # lock on a deleted file, which protects nothing.  Only a lock on the file at the path counts.
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = os.pread(fd, 4096, 0)
        if previous.strip():
            self.log(f"taking over the stale lock of {_describe(previous)}: that process is no longer running")
        mine = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                           "since": time.strftime("%Y-%m-%dT%H:%M:%S")}).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, mine, 0)
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)  # while still locked: nobody can take a lock on it meanwhile
        finally:
            os.close(self._fd)  # closing releases the flock
            self._fd = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
