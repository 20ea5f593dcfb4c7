"""Reply parsing: one list of exactly ``n`` labels in {0, 1, 2, 3}.

Tolerated: surrounding whitespace, a Markdown code fence, a short preamble ("Preferences: [0, 1, ...]")
and a trailing full stop; the brackets may be missing when the reply is nothing but the values.
Anything else (several lists, other numbers, the wrong count, long prose) is a ``ReplyError``.
"""

from __future__ import annotations

import re

VALID = frozenset({0, 1, 2, 3})
MAX_PREAMBLE = 200  # characters of text allowed before the list
_FENCE = re.compile(r"^```[A-Za-z0-9_-]*\s*\n?(.*?)\n?```$", re.DOTALL)
_LIST = re.compile(r"\[([^\[\]]*)\]")
_BARE = re.compile(r"^\s*\d+(\s*[,\s]\s*\d+)*\s*$")


class ReplyError(ValueError):
    """A reply that is not exactly one list of the expected labels."""


def _values(body: str, n: int) -> list[int]:
    items = [tok for tok in re.split(r"[,\s]+", body.strip()) if tok]
    if not all(re.fullmatch(r"\d+", tok) for tok in items):
        raise ReplyError(f"non-integer entries in {body.strip()!r}")
    values = [int(tok) for tok in items]
    if len(values) != n:
        raise ReplyError(f"expected {n} labels, got {len(values)}")
    bad = [v for v in values if v not in VALID]
    if bad:
        raise ReplyError(f"label {bad[0]} is not one of 0, 1, 2, 3")
    return values


def parse_reply(text: str | None, n: int) -> list[int]:
    """The ``n`` labels of one reply, or ``ReplyError`` saying why not."""
    if text is None or not text.strip():
        raise ReplyError("empty reply")
    body = text.strip()
    fence = _FENCE.match(body)
    if fence:
        body = fence.group(1).strip()
    lists = _LIST.findall(body)
    if not lists:
        if _BARE.match(body):
            return _values(body, n)
        raise ReplyError("no list of labels found")
    if len(lists) > 1:
        raise ReplyError(f"found {len(lists)} lists; expected exactly one")
    before, after = body.split("[", 1)[0], body.rsplit("]", 1)[1]
    if len(before.strip()) > MAX_PREAMBLE:
        raise ReplyError("too much text before the list")
    if after.strip(" \t\r\n.`"):
        raise ReplyError("text after the list")
    return _values(lists[0], n)
