"""The LLM labeller: any litellm model string, asked ``samples`` times per prompt, majority vote per pair.

- Async with at most ``concurrency`` requests in flight.
- ``n`` samples in one call where the provider supports it (``use_n`` = None asks litellm), else one
  call per sample.
- Retries (tenacity) with exponential backoff and jitter for rate limits, timeouts, connection and
  server errors; a Retry-After header from the server is honoured.  litellm's and the OpenAI client's
  own retries are switched off so that only this policy runs.
- Every reply goes to the persistent cache (``labels.cache``) the moment it arrives; cached samples are
  never requested again.
- Cost from the usage of each call (``labels.cost``); ``max_cost_usd`` is checked before each request
  (a request that fits only once others in flight settle waits for them; the cap ends labelling only
  when spent + its estimate exceeds it).  A batch cut short by the cap has ``budget_hit`` set; what
  follows (``llm.on_budget``) is the caller's to do.
- A request that fails for good is counted by type and HTTP status, with how many attempts it made;
  401/402/403/404 raise ``LabellerError`` (naming the setting to fix, never the key).
- The API key is read from the environment variable ``llm.api_key_env`` (or the provider's default
  variable, read by litellm) and only ever handed to litellm: it is not cached, logged or stored.
  Whether it is there is checked before any work (``read_api_key``): without ``api_key_env``, litellm
  names the variables the provider reads (``missing_key_variables``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import email.utils
import os
import random
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import tenacity

from lapp_cli.labels.base import (
    LabelBatch,
    LabelContext,
    LabelCounts,
    LabellerError,
    agreement_rate,
    batch_from_votes,
)
from lapp_cli.labels.cache import CachedReply, ReplyCache
from lapp_cli.labels.cost import Budget, Pricing, Verdict
from lapp_cli.labels.parse import ReplyError, parse_reply
from lapp_cli.labels.scripted import ScriptedTeacher
from lapp_cli.pairs import PairSet
from lapp_cli.prompts import Prompt, PromptBuilder, count_tokens, import_litellm
from lapp_cli.spec.models import LlmSpec, TaskSpec

RETRY_STATUS = {408, 409, 429}
FATAL_STATUS = {401, 402, 403, 404}


def read_api_key(llm: LlmSpec) -> str | None:
    """The key from the variable ``llm.api_key_env`` names (None: litellm reads the provider's default
    variable, e.g. OPENAI_API_KEY); LabellerError when that variable is unset or empty, or, without
    ``api_key_env``, when the provider's own key variable is unset (nothing could be sent)."""
    name = llm.api_key_env
    if name is None:
        missing = missing_key_variables(llm)
        if missing:
            raise LabellerError(f"{llm.labeller} reads its API key from {' or '.join(missing)}, which is not set"
                                f"{_LOCAL_NOTE if _is_local(llm.api_base) else ''}: export it, or set "
                                "llm.api_key_env to the name of the variable that holds the key", "llm.labeller")
        return None
    key = os.environ.get(name)
    if not key:
        raise LabellerError(f"environment variable {name} (llm.api_key_env) is not set", "llm.api_key_env")
    return key


# litellm's openai provider sends nothing without a key, even to a server on this machine that checks none
_LOCAL_NOTE = " (litellm wants one even for a local server: any value does if the server checks none)"


def missing_key_variables(llm: LlmSpec) -> list[str]:
    """The variables litellm would read the labeller's API key from, when none of them is set: those it
    reports missing that an ``api_key`` would stand in for (litellm's own list per provider; other missing
    settings such as a project or region have other sources and are not checked).  A key, base URL or API
    version passed in ``llm.api_base`` / ``llm.extra`` counts as given."""
    extra = llm.extra
    if extra.get("api_key"):
        return []
    given = {"api_base": llm.api_base or _text(extra.get("api_base")), "api_version": _text(extra.get("api_version"))}
    litellm = import_litellm()
    try:
        missing = litellm.validate_environment(model=llm.labeller, **given)["missing_keys"]
        if not missing:
            return []
        with_key = set(litellm.validate_environment(model=llm.labeller, api_key="given", **given)["missing_keys"])
    except Exception:  # a model string litellm cannot place: nothing to check here (the request will say)
        return []
    return [name for name in missing if name not in with_key]


def _text(value: object) -> str | None:
    return value if isinstance(value, str) and value else None


def _is_local(url: str | None) -> bool:
    from urllib.parse import urlsplit

    try:
        host = urlsplit(url).hostname if url else None
    except ValueError:
        return False
    return host in ("localhost", "::1") or (host or "").startswith("127.")


class _Refused(Exception):
    """The budget refused a request (never retried)."""


class _Failed(Exception):
    """A request that failed for good: what it was (type and HTTP status, never the message, which may quote
    request details) and how many attempts were made."""

    def __init__(self, kind: str, attempts: int) -> None:
        super().__init__(kind)
        self.kind, self.attempts = kind, attempts


def retries_text(attempts: Sequence[int]) -> str:
    """How often failed requests were retried, as it happened: "without a retry", "after 5 retries"..."""
    low, high = min(attempts) - 1, max(attempts) - 1
    if high <= 0:
        return "without a retry"
    if low == high:
        return f"after {high} {'retry' if high == 1 else 'retries'}"
    return f"after {low} to {high} retries"


def error_kind(exc: BaseException) -> str:
    code = _status(exc)
    return type(exc).__name__ + (f", HTTP {code}" if code else "")


def as_text(content: object) -> str:
    """Reply content as text the cache can store: lone surrogates (from JSON escapes) become U+FFFD."""
    text = content if isinstance(content, str) else ("" if content is None else str(content))
    return text.encode("utf-8", "surrogatepass").decode("utf-8", "replace")


def supports_n(model: str) -> bool:
    litellm = import_litellm()
    try:
        name, provider, _, _ = litellm.get_llm_provider(model)
        params = litellm.get_supported_openai_params(model=name, custom_llm_provider=provider) or []
    except Exception:  # an unknown provider: fall back to one call per sample
        return False
    return "n" in params


def _status(exc: BaseException) -> int | None:
    code = getattr(exc, "status_code", None)
    return code if isinstance(code, int) else None


def is_retryable(exc: BaseException) -> bool:
    litellm = import_litellm()
    if isinstance(exc, (litellm.Timeout, litellm.APIConnectionError, litellm.RateLimitError,
                        litellm.InternalServerError, litellm.ServiceUnavailableError, litellm.BadGatewayError)):
        return True
    code = _status(exc)
    return code is not None and (code in RETRY_STATUS or code >= 500)


def retry_after_seconds(exc: BaseException) -> float | None:
    """Seconds the server asked us to wait (Retry-After / retry-after-ms), if it said."""
    headers: Any = getattr(exc, "litellm_response_headers", None) or getattr(
        getattr(exc, "response", None), "headers", None)
    if not headers:
        return None
    try:
        ms = headers.get("retry-after-ms")
        if ms is not None:
            return max(float(ms) / 1000.0, 0.0)
        value = headers.get("retry-after")
        if value is None:
            return None
        try:
            return max(float(value), 0.0)
        except ValueError:
            when = email.utils.parsedate_to_datetime(value)
            return max(when.timestamp() - time.time(), 0.0)
    except (TypeError, ValueError, AttributeError):
        return None


class wait_retry_after_or_backoff(tenacity.wait.wait_base):
    """The server's Retry-After when given (capped), else exponential backoff with jitter."""

    def __init__(self, initial: float, maximum: float) -> None:
        self.maximum = maximum
        self.backoff = tenacity.wait_exponential(multiplier=initial, max=maximum) + tenacity.wait_random(0, initial)

    def __call__(self, retry_state: tenacity.RetryCallState) -> float:
        exc = retry_state.outcome.exception() if retry_state.outcome else None
        asked = retry_after_seconds(exc) if exc is not None else None
        if asked is not None:
            return min(asked + random.uniform(0, 0.1), self.maximum)
        return float(self.backoff(retry_state))


@dataclass
class _PromptResult:
    replies: dict[int, str] = field(default_factory=dict)
    budget_skipped: bool = False
    request_errors: int = 0
    failed_attempts: list[int] = field(default_factory=list)  # attempts made by each request that failed
    last_error: str = ""


class LitellmLabeller:
    def __init__(self, spec: TaskSpec, *, spent_usd: float = 0.0, builder: PromptBuilder | None = None) -> None:
        self.spec, self.llm = spec, spec.llm
        self.model = spec.llm.labeller
        self.name = self.model
        self.builder = builder or PromptBuilder(spec)
        self.use_n = supports_n(self.model) if spec.llm.use_n is None else spec.llm.use_n
        self.pricing = Pricing(self.model, spec.llm)
        self.budget = Budget(spec.llm.max_cost_usd, spent_usd)
        self.cache = ReplyCache(spec.llm.cache)
        seed = spec.teacher.seed if spec.teacher.seed is not None else spec.sim.seed
        self.rng = np.random.default_rng(seed + 2)
        self._teacher = None
        if spec.llm.scripted_agreement and spec.teacher.criteria:
            self._teacher = ScriptedTeacher(spec.teacher, spec.sim.policy_dt, seed)

    @property
    def spent_usd(self) -> float:
        return self.budget.spent

    def _api_key(self) -> str | None:
        return read_api_key(self.llm)

    # --- public --------------------------------------------------------------------------------

    def label(self, pairs: PairSet, context: LabelContext | None = None) -> LabelBatch:
        api_key = self._api_key()  # before anything else: a missing key is known without any work
        prompts = self.builder.prompts(pairs)
        coro = self._run(prompts, api_key, context)
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            results, stats = asyncio.run(coro)
        else:  # called from inside an event loop (e.g. a notebook): run on a private loop in a thread
            with concurrent.futures.ThreadPoolExecutor(1) as pool:
                results, stats = pool.submit(asyncio.run, coro).result()
        # a cap reached sets batch.budget_hit: the caller applies llm.on_budget (lapp label exits 3, lapp train
        # checkpoints and stops) with the labels obtained before it in hand
        return self._collect(pairs, prompts, results, stats)

    # --- async core ----------------------------------------------------------------------------

    async def _run(self, prompts: Sequence[Prompt], api_key: str | None, context: LabelContext | None
                   ) -> tuple[list[_PromptResult], dict[str, Any]]:
        stats: dict[str, Any] = {"prompt_tokens": 0, "completion_tokens": 0, "cost": 0.0, "cost_unknown": 0,
                                 "cached_cost": 0.0, "cached_cost_unknown": 0, "requests": 0, "retries": 0,
                                 "cache_hits": 0}
        sem = asyncio.Semaphore(self.llm.concurrency)
        self._settled = asyncio.Event()  # set (and replaced) at each settle; per label() call, as is its loop
        done = 0

        async def one(p: Prompt) -> _PromptResult:
            nonlocal done
            result = await self._prompt(p, api_key, sem, stats)
            done += 1
            if context is not None and context.progress is not None:
                context.progress(done, len(prompts))
            return result

        tasks = [asyncio.ensure_future(one(p)) for p in prompts]
        try:
            results = list(await asyncio.gather(*tasks))
        except BaseException:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            raise
        return results, stats

    async def _prompt(self, prompt: Prompt, api_key: str | None, sem: asyncio.Semaphore,
                      stats: dict[str, Any]) -> _PromptResult:
        messages = prompt.messages
        samples = range(self.llm.samples)
        cached = self.cache.get(self.model, messages, samples)
        result = _PromptResult({i: r.content for i, r in cached.items()})
        stats["cache_hits"] += len(cached)
        for r in cached.values():
            if r.cost_usd is None:
                stats["cached_cost_unknown"] += 1
            else:
                stats["cached_cost"] += r.cost_usd
        missing = [i for i in samples if i not in cached]
        if not missing:
            return result
        if self.budget.exhausted:  # nothing more will be sent: keep what the cache had
            result.budget_skipped = True
            return result
        counted = await asyncio.to_thread(count_tokens, self.model, messages)
        groups = [missing] if self.use_n else [[i] for i in missing]

        async def fetch(group: list[int]) -> None:
            try:
                replies = await self._request(messages, group, counted, api_key, sem, stats)
            except _Refused:
                result.budget_skipped = True
                return
            except _Failed as exc:
                result.request_errors += 1
                result.failed_attempts.append(exc.attempts)
                result.last_error = exc.kind
                return
            result.replies.update({i: r.content for i, r in replies.items()})

        await asyncio.gather(*(fetch(g) for g in groups))
        return result

    async def _request(self, messages: list[dict[str, str]], group: list[int], counted: int,
                       api_key: str | None, sem: asyncio.Semaphore, stats: dict[str, Any]) -> dict[int, CachedReply]:
        litellm = import_litellm()
        n = len(group)
        estimate = self.pricing.estimate(counted, n, self.llm.max_tokens, use_n=True)
        kwargs: dict[str, Any] = {"model": self.model, "messages": messages, "temperature": self.llm.temperature,
                                  "max_tokens": self.llm.max_tokens, "timeout": self.llm.timeout_s,
                                  "max_retries": 0, "num_retries": 0, **self.llm.extra}
        if n > 1:
            kwargs["n"] = n
        if self.llm.api_base:
            kwargs["api_base"] = self.llm.api_base
        if api_key is not None:
            kwargs["api_key"] = api_key

        attempts = 0

        async def attempt() -> Any:
            nonlocal attempts
            async with sem:
                await self._reserve(estimate)
                attempts += 1
                try:
                    response = await litellm.acompletion(**kwargs)
                except BaseException as exc:
                    # a timed-out request may still be billed: keep its estimate charged
                    self._settle(estimate, estimate if isinstance(exc, litellm.Timeout) else None)
                    raise
                usage = getattr(response, "usage", None)
                p_tok = int(getattr(usage, "prompt_tokens", 0) or 0)
                c_tok = int(getattr(usage, "completion_tokens", 0) or 0)
                # a provider's prompt cache bills the reused prefix at its cached-input price
                cached = int(getattr(getattr(usage, "prompt_tokens_details", None), "cached_tokens", 0) or 0)
                cost = self.pricing.cost(p_tok, c_tok, cached) if usage is not None else estimate
                self._settle(estimate, cost)
                stats["requests"] += 1
                stats["prompt_tokens"] += p_tok
                stats["completion_tokens"] += c_tok
                if cost is None:
                    stats["cost_unknown"] += 1
                else:
                    stats["cost"] += cost
                return response, p_tok, c_tok, cost

        def before_sleep(state: tenacity.RetryCallState) -> None:
            stats["retries"] += 1

        retrying = tenacity.AsyncRetrying(
            stop=tenacity.stop_after_attempt(self.llm.retries + 1),
            wait=wait_retry_after_or_backoff(self.llm.backoff_initial_s, self.llm.backoff_max_s),
            retry=tenacity.retry_if_exception(lambda e: not isinstance(e, _Refused) and is_retryable(e)),
            before_sleep=before_sleep, reraise=True)
        try:
            response, p_tok, c_tok, cost = await retrying(attempt)
        except _Refused:
            raise
        except Exception as exc:
            if _status(exc) in FATAL_STATUS:
                raise self._fatal(exc) from None
            raise _Failed(error_kind(exc), attempts) from None
        contents = [as_text(getattr(getattr(c, "message", None), "content", None))
                    for c in (getattr(response, "choices", None) or [])][:n]
        share = len(contents) or 1
        replies = {i: CachedReply(text, p_tok // share, c_tok // share, None if cost is None else cost / share)
                   for i, text in zip(group, contents, strict=False)}
        await asyncio.to_thread(self.cache.put, self.model, messages, replies)
        return replies

    def _fatal(self, exc: BaseException) -> LabellerError:
        """The one-line error for a status no retry can fix; it names settings, never the key."""
        code = _status(exc)
        key_var = self.llm.api_key_env or "the provider's API key variable"
        if code in (401, 403):
            why, key = f"the server rejected the API key from {key_var}", "llm.api_key_env"
        elif code == 402:
            why, key = "payment required: the account behind the API key has no credit", "llm.api_key_env"
        else:
            why, key = "model or endpoint not found: check the model name and llm.api_base", "llm.labeller"
        return LabellerError(f"{self.model}: {type(exc).__name__} (HTTP {code}): {why}", key)

    async def _reserve(self, estimate: float | None) -> None:
        """Reserve ``estimate`` under the cap, waiting while only other requests' reservations are in the way."""
        while (verdict := self.budget.reserve(estimate)) is Verdict.WAIT:
            await self._settled.wait()  # one loop, no await between the check and here: no settle is missed
        if verdict is Verdict.REFUSED:
            raise _Refused

    def _settle(self, estimate: float | None, actual: float | None) -> None:
        self.budget.settle(estimate, actual)
        self._settled.set()  # wake every waiter, then arm a fresh event for the next settle
        self._settled = asyncio.Event()

    # --- votes ---------------------------------------------------------------------------------

    def _collect(self, pairs: PairSet, prompts: Sequence[Prompt], results: Sequence[_PromptResult],
                 stats: Mapping[str, Any]) -> LabelBatch:
        counts = LabelCounts()
        votes = np.zeros((len(pairs), 4), dtype=np.int32)
        for prompt, res in zip(prompts, results, strict=True):
            k = len(prompt.index)
            valid = []
            for i in sorted(res.replies):
                counts.replies += 1
                try:
                    valid.append(parse_reply(res.replies[i], k))
                except ReplyError:
                    counts.errors += 1
            counts.request_errors += res.request_errors
            counts.budget_skipped += int(res.budget_skipped and not valid)
            if not valid:
                counts.failed_prompts += int(not res.budget_skipped)
                continue
            arr = np.asarray(valid, dtype=np.int64)
            for label in range(4):
                votes[prompt.index, label] = (arr == label).sum(axis=0)
                counts.samples[label] += int((arr == label).sum())
        counts.requests, counts.retries, counts.cache_hits = stats["requests"], stats["retries"], stats["cache_hits"]
        batch, winner = batch_from_votes(pairs, votes, self.rng, self.name, counts)
        batch.prompt_tokens, batch.completion_tokens = stats["prompt_tokens"], stats["completion_tokens"]
        # without prices nothing is known, not even of a request that failed (it may have been billed)
        known = self.pricing.known
        batch.cost_usd = stats["cost"] if known and not stats["cost_unknown"] else None
        batch.cached_cost_usd = stats["cached_cost"] if known and not stats["cached_cost_unknown"] else None
        errors = [r.last_error for r in results if r.last_error]
        if errors:
            batch.last_error = errors[-1]
            attempts = [a for r in results for a in r.failed_attempts]
            batch.notes.append(f"{counts.request_errors} request(s) failed {retries_text(attempts)} "
                               f"(last: {errors[-1]}); their pairs are unlabelled")
        if not self.pricing.known:
            batch.notes.append(f"cost unknown: {self.model} is not in litellm's price map and the task file "
                               "gives no llm.price_input_per_mtok / price_output_per_mtok; "
                               "max_cost_usd cannot be enforced")
        if self._teacher is not None and len(pairs):
            if "dt" in pairs.meta:
                self._teacher.dt = float(pairs.meta["dt"])
            try:
                batch.agreement, batch.agreement_pairs = agreement_rate(winner, self._teacher.ideal(pairs))
            except KeyError as exc:
                batch.notes.append(f"no scripted agreement: {exc.args[0]}")
        if self.budget.exhausted:
            batch.budget_hit = True
            what = "stopping" if self.llm.on_budget == "stop" else "continuing with the labels it has"
            batch.notes.append(f"budget cap max_cost_usd = ${self.llm.max_cost_usd:g} reached "
                               f"(spent ${self.budget.spent:.4f}); {counts.budget_skipped} prompt(s) not sent; {what}")
        return batch
