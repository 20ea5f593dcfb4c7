"""Prices and the spending cap.

Prices come from litellm's bundled (offline) price map; for a model it does not know, from the task
file's ``llm.price_input_per_mtok`` / ``price_output_per_mtok`` (USD per million tokens); otherwise the
cost is unknown (``None``), never silently zero.

``Budget`` enforces ``max_cost_usd``: a request is sent only after its worst-case estimate (prompt tokens
with a margin, plus ``max_tokens`` for every sample) has been reserved below the cap; when it returns,
the reservation is replaced by the real cost.  A timed-out request may still be billed, so its estimate
stays charged.  Many requests in flight can therefore never add up past the cap.

The cap is reached only when what was *spent* plus this request's estimate exceeds it.  A request that
does not fit only because of other requests' reservations waits for them to settle (their real cost is
usually far below the worst case) instead of ending the labelling.
"""

from __future__ import annotations

import enum
import threading
from typing import TYPE_CHECKING

from lapp_cli.prompts import import_litellm

if TYPE_CHECKING:
    from lapp_cli.spec.models import LlmSpec


def prompt_estimate(counted_tokens: int) -> int:
    """Counted prompt tokens plus a margin for per-message overhead and tokenizer differences."""
    return int(counted_tokens * 1.05) + 16


# Providers bill a cached prompt prefix at a lower price only from this many prompt tokens (OpenAI's rule).
MIN_CACHED_PREFIX = 1024


class Pricing:
    def __init__(self, model: str, llm: LlmSpec) -> None:
        self.model = model
        self._in = self._out = None
        self.cached_input: float | None = None  # USD per cached prompt token, where the price map has one
        try:
            litellm = import_litellm()
            inp, out = litellm.cost_per_token(model=model, prompt_tokens=1_000_000, completion_tokens=1_000_000)
            self._in, self._out = float(inp) / 1e6, float(out) / 1e6
            self.source = "litellm price map"
            try:
                cached = litellm.get_model_info(model).get("cache_read_input_token_cost")
                self.cached_input = None if cached is None else float(cached)
            except Exception:  # no entry with cache prices: cached tokens are billed as input
                self.cached_input = None
        except Exception:  # litellm raises several types for a model it cannot price
            if llm.price_input_per_mtok is not None and llm.price_output_per_mtok is not None:
                self._in, self._out = llm.price_input_per_mtok / 1e6, llm.price_output_per_mtok / 1e6
                self.source = "task file prices"
            else:
                self.source = "unknown"

    @property
    def known(self) -> bool:
        return self._in is not None

    def cost(self, prompt_tokens: int, completion_tokens: int, cached_tokens: int = 0) -> float | None:
        """USD of one call; ``cached_tokens`` of the prompt tokens at the cached-input price (when known)."""
        if self._in is None or self._out is None:
            return None
        cached = min(max(cached_tokens, 0), prompt_tokens)
        cached_price = self._in if self.cached_input is None else self.cached_input
        return (prompt_tokens - cached) * self._in + cached * cached_price + completion_tokens * self._out

    def estimate(self, counted_prompt_tokens: int, samples: int, max_tokens: int, use_n: bool) -> float | None:
        """Worst-case cost of getting ``samples`` replies: one call with n, or one call per sample."""
        calls, per_call = (1, samples) if use_n else (samples, 1)
        one = self.cost(prompt_estimate(counted_prompt_tokens), max_tokens * per_call)
        return None if one is None else calls * one


class Verdict(enum.Enum):
    SEND = "send"  # reserved: send the request
    WAIT = "wait"  # fits once requests in flight settle: ask again after the next settle
    REFUSED = "refused"  # the cap is reached: send nothing more


class Budget:
    """Thread-safe spend tracking against a hard cap (``None`` estimates cannot be checked)."""

    def __init__(self, cap_usd: float, spent_usd: float = 0.0) -> None:
        self.cap = cap_usd
        self.spent = spent_usd
        self.reserved = 0.0
        self.in_flight = 0  # reservations not yet settled
        self.exhausted = False
        self._lock = threading.Lock()

    def reserve(self, estimate: float | None) -> Verdict:
        with self._lock:
            if self.exhausted:
                return Verdict.REFUSED
            if estimate is None:
                return Verdict.SEND
            if self.spent + estimate > self.cap:
                self.exhausted = True  # from now on no new requests: the run goes on with what it has
                return Verdict.REFUSED
            if self.spent + self.reserved + estimate > self.cap and self.in_flight:
                return Verdict.WAIT
            self.reserved += estimate
            self.in_flight += 1
            return Verdict.SEND

    def settle(self, estimate: float | None, actual: float | None) -> None:
        with self._lock:
            if estimate is not None:
                self.reserved = max(self.reserved - estimate, 0.0)
                self.in_flight -= 1
            if actual is not None:
                self.spent += actual
