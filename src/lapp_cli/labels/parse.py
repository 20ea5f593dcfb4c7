"""Reply parsing: one list of exactly ``n`` labels in {0, 1, 2, 3}.

Tolerated: surrounding whitespace, a Markdown code fence, a short preamble ("Preferences: [0, 1, ...]")
and a trailing full stop; the brackets may be missing when the reply is nothing but the values.
Anything else (several lists, other numbers, the wrong count, long prose) is a ``ReplyError``.

A reply is untrusted text: whatever it holds (thousands of digits, NUL bytes, nested brackets, lone
surrogates, megabytes), ``parse_reply`` returns labels or raises ``ReplyError`` (counted, never a crash).
Every pattern below is linear in the text, and the text is capped before any of them runs.
"""

from __future__ import annotations

import re

VALID = frozenset({0, 1, 2, 3})
MAX_PREAMBLE = 200  # characters of text allowed before the list
MAX_REPLY = 4000  # a valid reply of 50 labels with preamble and fence is far shorter
_FENCE = re.compile(r"^```[A-Za-z0-9_-]*[ \t]*\n?(.*?)\n?```$", re.DOTALL)
_LIST = re.compile(r"\[([^\[\]]*)\]")
_SEPARATOR = re.compile(r"[,\s]+")
_BARE_CHARS = frozenset("0123456789, \t\r\n")
_LABEL_TOKENS = {str(v): v for v in VALID}


class ReplyError(ValueError):
    """A reply that is not exactly one list of the expected labels."""


def _values(body: str, n: int) -> list[int]:
    items = [tok for tok in _SEPARATOR.split(body.strip()) if tok]
    # ASCII digits only: int() would also read "٣" or fail on 5000 digits (a plain ValueError)
    if not all(tok.isascii() and tok.isdigit() for tok in items):
        shown = body.strip()
        raise ReplyError(f"non-integer entries in {shown[:40]!r}{'...' if len(shown) > 40 else ''}")
    if len(items) != n:
        raise ReplyError(f"expected {n} labels, got {len(items)}")
    bad = [tok for tok in items if tok not in _LABEL_TOKENS]
    if bad:
        raise ReplyError(f"label {bad[0][:12]}{'...' if len(bad[0]) > 12 else ''} is not one of 0, 1, 2, 3")
    return [_LABEL_TOKENS[tok] for tok in items]


def parse_reply(text: object, n: int) -> list[int]:
    """The ``n`` labels of one reply, or ``ReplyError`` saying why not."""
    if text is None or (isinstance(text, str) and not text.strip()):
        raise ReplyError("empty reply")
    if not isinstance(text, str):
        raise ReplyError(f"reply is {type(text).__name__}, not text")
    body = text.strip()
    if len(body) > MAX_REPLY:
        raise ReplyError(f"reply too long ({len(body)} characters)")
    fence = _FENCE.match(body)
    if fence:
        body = fence.group(1).strip()
    lists = _LIST.findall(body)
    if not lists:
        if any(c.isdigit() for c in body) and set(body) <= _BARE_CHARS and body[0].isdigit() \
                and body[-1].isdigit():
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
