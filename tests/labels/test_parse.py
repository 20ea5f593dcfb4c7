"""Reply parsing: tolerated and rejected replies, and random and mutated ones."""

from __future__ import annotations

import time

import numpy as np
import pytest

from lapp_cli.labels import ReplyError, parse_reply

pytestmark = pytest.mark.unit


# --- 9. any reply ends as labels or a counted error ------------------------------------------------------


PIECES = ["[", "]", ",", " ", "\n", "0", "1", "2", "3", "7", "-", ".", "```", "```json\n", "\x00", "\ud800",
          "\udcff", "\ufeff", "٣", "²", "1" * 5000, "9" * 4301, "[" * 3000, "]" * 3000, "Preferences: ", "é",
          " " * 5000, "\t", "\r\n", "0, 1, 0, 2, 3", "[0, 1, 0, 2, 3]"]


def test_reply_parser_survives_random_and_mutated_replies() -> None:
    rng = np.random.default_rng(7)
    seeds = ["[0, 1, 0, 2, 3]", "```\n[0, 1, 0, 2, 3]\n```", "Preferences: [0, 1, 0, 2, 3].", "0 1 0 2 3"]
    start, parsed, refused = time.monotonic(), 0, 0
    for i in range(4000):
        if i % 2:  # mutate a valid reply: insert, delete or replace a piece
            text = seeds[int(rng.integers(len(seeds)))]
            for _ in range(int(rng.integers(1, 4))):
                pos = int(rng.integers(len(text) + 1))
                piece = PIECES[int(rng.integers(len(PIECES)))]
                cut = int(rng.integers(0, 3))
                text = text[:pos] + piece + text[pos + cut:]
        else:  # random concatenation of pieces
            text = "".join(PIECES[int(k)] for k in rng.integers(len(PIECES), size=int(rng.integers(1, 12))))
        try:
            labels = parse_reply(text, 5)
        except ReplyError:
            refused += 1
        else:
            parsed += 1
            assert len(labels) == 5 and set(labels) <= {0, 1, 2, 3}
    assert time.monotonic() - start < 2.0
    assert parsed > 100 and refused > 1000  # both outcomes were exercised


# --- replies ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("text", [
    "[0, 1, 0, 2, 3]", "  [0,1,0,2,3]\n", "```\n[0, 1, 0, 2, 3]\n```", "```json\n[0, 1, 0, 2, 3]\n```",
    "Preferences: [0, 1, 0, 2, 3]", "[0, 1, 0, 2, 3].", "0, 1, 0, 2, 3", "0 1 0 2 3",
])
def test_tolerated_replies(text: str) -> None:
    assert parse_reply(text, 5) == [0, 1, 0, 2, 3]


@pytest.mark.parametrize(("text", "why"), [
    ("[0, 1, 0, 2]", "expected 5"), ("[0, 1, 0, 2, 1, 1]", "expected 5"), ("[0, 1, 4, 2, 1]", "not one of"),
    ("[0, 1, a, 2, 1]", "non-integer"), ("[0.5, 1, 0, 2, 1]", "non-integer"), ("", "empty"), (None, "empty"),
    ("I prefer the first ones.", "no list"), ("[0, 1] and [0, 1, 0]", "2 lists"),
    ("[0, 1, 0, 2, 1] because the first robot walks faster", "text after"),
    ("x" * 300 + " [0, 1, 0, 2, 1]", "too much text"),
])
def test_rejected_replies(text: str | None, why: str) -> None:
    with pytest.raises(ReplyError, match=why):
        parse_reply(text, 5)
