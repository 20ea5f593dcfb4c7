"""What ``lapp label`` does: a no-network dry run of the first prompt, and labelling a saved pair file.

Everything printed here that holds a path, a model name or a message is plain text (``Text`` or escaped),
never rich markup: a path such as ``runs/x[/y]`` would otherwise break or vanish from the output.

Failure behaviour of ``run_label``: the output path is checked before any pair is labelled (nothing is paid
for a file that cannot be written); when no pair gets a usable label (every request failed, every reply
was unreadable, the budget sent nothing...) nothing is written -- an existing file at ``--out`` is left as
it was -- and ``LabellingFailed`` says why in one line (``lapp label`` exits 1).  Replies that did arrive
are in the reply cache either way, so a rerun pays only for what is missing.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from lapp_backends import load_backend_class

from lapp_cli.io import check_writable
from lapp_cli.labels import LabelBatch, LabelContext, is_llm, make_labeller
from lapp_cli.labels.base import LABEL_NAMES
from lapp_cli.labels.cost import MIN_CACHED_PREFIX, Pricing
from lapp_cli.labels.llm import supports_n
from lapp_cli.pairs import PairSet
from lapp_cli.predictor.queries import decayed, planned_pairs
from lapp_cli.prompts import REFERENCE_MODEL, PromptBuilder, count_tokens, reply_example
from lapp_cli.segments import buffer_for
from lapp_cli.spec.errors import SpecError

if TYPE_CHECKING:
    from rich.console import Console

    from lapp_cli.spec.models import TaskSpec


class LabellingFailed(RuntimeError):
    """No pair got a usable label; the message says why in one line (counts, last error type, never details)."""


def rollout_pairs(spec: TaskSpec, num_pairs: int, seed: int | None = None) -> PairSet:
    """Pairs from a short rollout of the task's backend with a uniformly random policy."""
    import torch
    T = spec.prompt.segment_length
    num_envs = max(2 * num_pairs, 2)
    backend = load_backend_class(spec.sim.backend)(spec.sim.model_copy(update={"num_envs": num_envs}))
    gen = torch.Generator().manual_seed(spec.sim.seed if seed is None else seed)
    buffer = buffer_for(spec, num_envs)
    try:
        backend.reset()
        finished = 0
        for step in range(8 * T):
            actions = torch.rand(num_envs, backend.num_actions, generator=gen) * 2.0 - 1.0
            result = backend.step(actions)
            buffer.record(backend.state, actions)
            done = result.dones
            finished += int((done & torch.as_tensor(buffer.ready())).sum())
            buffer.end_episodes(done)
            if bool(done.any()):
                backend.reset(done.nonzero().flatten())
            if step + 1 >= T and int(buffer.ready().sum()) + finished >= 2 * num_pairs:
                break
    finally:
        backend.close()
    buffer.end_iteration(-1)
    pairs = buffer.sample_pairs(num_pairs)
    pairs.meta["rollout"] = "random policy"
    return pairs


def labelling_schedule(spec: TaskSpec) -> int:
    """Pairs a whole run labels: the initial set plus M*K pairs every M = relabel_interval iterations, K
    decaying round by round under ``preference.queries`` (at most that many when it may stop asking)."""
    return planned_pairs(spec.preference, spec.train.iterations)


def labelling_rounds(spec: TaskSpec) -> list[int]:
    """Pairs of each labelling of a run, in order: the initial set, then one entry per relabel round (the
    schedule ``labelling_schedule`` sums)."""
    pref = spec.preference
    return [pref.initial_pairs] + [pref.relabel_interval * decayed(pref, r)
                                   for r in range(spec.train.iterations // pref.relabel_interval)]


def schedule_text(spec: TaskSpec, run_pairs: int, run_prompts: int) -> str:
    """The dry run's line on the run's questions: how many, chosen how."""
    pref, q = spec.preference, spec.preference.queries
    rounds = spec.train.iterations // pref.relabel_interval
    per_round = (f"{rounds} rounds x {pref.relabel_interval * pref.pairs_per_iteration}" if q.decay == 1.0 else
                 f"{rounds} rounds from {pref.relabel_interval * pref.pairs_per_iteration}, x{q.decay:g} a round "
                 f"(floor {pref.relabel_interval * q.min_pairs_per_iteration})")
    chosen = ("at random" if q.rule == "uniform" else
              f"by {q.rule} among {q.candidates}x candidates" + (f", {q.uniform_share:.0%} at random"
                                                                 if q.uniform_share else ""))
    stop = (f"; at most: asking stops after {q.stop_after_stable} stable rounds" if q.stop_after_stable else "")
    return (f"{run_pairs} pairs = {pref.initial_pairs} initial + {per_round}, {chosen}{stop}; "
            f"{run_prompts} prompts")


def estimate_bill(spec: TaskSpec, pairs: PairSet) -> dict[str, Any]:
    """Token counts and prices of the prompts ``pairs`` make (the first ``pairs_per_prompt`` of them), and the
    bill of a whole run of ``spec`` under its schedule; no network.  For a scripted labeller the counts and
    prices are the paper's model's (``REFERENCE_MODEL``)."""
    k = spec.prompt.pairs_per_prompt
    if len(pairs) == 0:
        raise ValueError("no pairs to render (the segment file is empty)")
    first = pairs.subset(np.arange(min(k, len(pairs))))
    prompt = PromptBuilder(spec).prompts(first)[0]
    llm = is_llm(spec.llm.labeller)
    model = spec.llm.labeller if llm else REFERENCE_MODEL
    tokens = count_tokens(model, prompt.messages)
    system_tokens = count_tokens(model, prompt.messages[:1])
    other_style = "verbose" if spec.prompt.serialization == "compact" else "compact"
    other_tokens = count_tokens(model, PromptBuilder(spec, style=other_style).prompts(first)[0].messages)
    reply_tokens = count_tokens(model, [{"role": "assistant", "content": reply_example(k)}])
    samples, max_tokens = spec.llm.samples, spec.llm.max_tokens
    use_n = supports_n(model) if spec.llm.use_n is None else spec.llm.use_n
    pricing = Pricing(model, spec.llm)
    calls = 1 if use_n else samples
    expected = pricing.cost(calls * tokens, samples * reply_tokens)
    worst = pricing.estimate(tokens, samples, max_tokens, use_n)
    run_pairs = labelling_schedule(spec)
    round_prompts = [math.ceil(n / k) for n in labelling_rounds(spec)]  # each labelling fills its last prompt
    run_prompts = sum(round_prompts)
    # every prompt repeats the system message: a provider's prompt cache bills it at the cached-input price
    # after the first call, but only for a prefix of MIN_CACHED_PREFIX tokens or more
    cached_one = (pricing.cost(calls * tokens, samples * reply_tokens, cached_tokens=calls * system_tokens)
                  if pricing.cached_input is not None and system_tokens >= MIN_CACHED_PREFIX else expected)
    return {"model": model, "note": "" if llm else f" (labeller is {spec.llm.labeller!r}; counted as "
                                                  f"{REFERENCE_MODEL}, the paper's model)",
            "prompt": prompt, "pairs_shown": len(first), "tokens_per_prompt": tokens, "system_tokens": system_tokens,
            "tokens_per_pair": (tokens - system_tokens) / len(first), "other_style": other_style,
            "other_style_tokens": other_tokens, "reply_tokens": reply_tokens, "samples": samples, "use_n": use_n,
            "max_tokens": max_tokens, "prices": pricing.source, "cached_input_price": pricing.cached_input,
            "prefix_cacheable": system_tokens >= MIN_CACHED_PREFIX, "prompt_cost_expected": expected,
            "prompt_cost_max": worst, "run_pairs": run_pairs, "run_prompts": run_prompts,
            "round_prompts": round_prompts,
            "run_cost_expected": None if expected is None else expected * run_prompts,
            "run_cost_max": None if worst is None else worst * run_prompts,
            "run_cost_cached_prefix": None if cached_one is None else cached_one * run_prompts}


def cap_reached(spec: TaskSpec, bill: dict[str, Any]) -> tuple[int, int] | None:
    """Where the budget cap stops a run of ``bill`` (from ``estimate_bill``) that pays the expected cost of
    each prompt: (labelling, prompts of it sent), labelling 0 the initial set; None when the expected bill
    fits the cap or is unknown.  A prompt is refused once what was spent plus its worst case is over the cap,
    as ``Budget`` does."""
    expected, worst, cap = bill["prompt_cost_expected"], bill["prompt_cost_max"], spec.llm.max_cost_usd
    if expected is None or worst is None or bill["run_cost_expected"] <= cap:
        return None
    # prompt n goes out while n expected costs spent plus its own worst case fit; the expected bill is over
    # the cap, so some prompt of the schedule is refused
    sent = 0 if worst > cap else min(math.floor((cap - worst) / expected) + 1, bill["run_prompts"] - 1)
    before = 0
    for labelling, prompts in enumerate(bill["round_prompts"]):
        if sent < before + prompts:
            return labelling, sent - before
        before += prompts
    raise AssertionError("unreachable: fewer prompts are sent than the schedule has")


def cap_text(spec: TaskSpec, bill: dict[str, Any]) -> str | None:
    """In words, what the cap does to a run of ``bill`` whose expected cost is over it: where labelling
    stops and what ``llm.on_budget`` does then; None when it fits (or the cost is unknown)."""
    reached = cap_reached(spec, bill)
    if reached is None:
        return None
    labelling, sent = reached
    rounds, prompts = len(bill["round_prompts"]) - 1, bill["round_prompts"][labelling]
    if labelling == 0 and sent == 0:
        stops = "no prompt fits under it, so the initial labelling sends nothing and the run has no labels to fit"
    else:
        where = ("the initial labelling" if labelling == 0 else
                 f"round {labelling} of {rounds} (at iteration {labelling * spec.preference.relabel_interval}"
                 f" of {spec.train.iterations})")
        if spec.llm.on_budget == "stop":
            then = "the run writes a checkpoint and stops (llm.on_budget = 'stop')"
        else:
            then = (f"training goes on to iteration {spec.train.iterations} without new labels "
                    "(llm.on_budget = 'continue')")
        stops = f"labelling stops about {sent} of {prompts} prompts into {where}, then {then}"
    need = math.ceil(bill["run_cost_max"] if bill["run_cost_max"] is not None else bill["run_cost_expected"])
    return f"{stops}; llm.max_cost_usd = {need} covers the whole schedule even at most"


def budget_warning(spec: TaskSpec) -> str | None:
    """The line ``lapp train`` prints at start when the run's LLM labeller is expected to reach the budget
    cap (``cap_text`` on the dry run's bill: a short random-policy rollout renders one prompt, nothing is
    sent); None for a free labeller (scripted, replay), a fitting bill or a model without prices."""
    if not spec.preference.enabled or not is_llm(spec.llm.labeller):
        return None
    if not Pricing(spec.llm.labeller, spec.llm).known:  # no bill to compare: the labeller says so itself
        return None
    bill = estimate_bill(spec, rollout_pairs(spec, spec.prompt.pairs_per_prompt))
    words = cap_text(spec, bill)
    if words is None:
        return None
    return (f"expected LLM bill of the schedule {usd(bill['run_cost_expected'])} ({bill['model']}, "
            f"{bill['run_prompts']} prompts) is over the cap llm.max_cost_usd = ${spec.llm.max_cost_usd:g}: {words}")


def run_label_dry_run(spec: TaskSpec, segments_path: str | Path | None, console: Console) -> dict[str, Any]:
    """Render the first prompt, show it, and print its token counts and the cost of one prompt and of a
    whole run. No network. Returns the numbers shown."""
    from rich.markup import escape
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    pairs = PairSet.load(segments_path) if segments_path else rollout_pairs(spec, spec.prompt.pairs_per_prompt)
    bill = estimate_bill(spec, pairs)
    prompt = bill.pop("prompt")
    console.print(Panel(Text(prompt.system), title="system message", title_align="left"))
    console.print(Panel(Text(prompt.user), title=f"user message ({bill['pairs_shown']} pairs)", title_align="left"))

    b = bill
    table = Table(title=escape(f"dry run: {spec.task.name}"), show_header=False)
    table.add_row("model", Text(b["model"] + b["note"]))
    table.add_row("serialization", spec.prompt.serialization)
    table.add_row("tokens per prompt", f"{b['tokens_per_prompt']} (system {b['system_tokens']})")
    table.add_row("tokens per pair", f"{b['tokens_per_pair']:.0f} (user message / pairs)")
    table.add_row(f"tokens per prompt if {b['other_style']}", str(b["other_style_tokens"]))
    table.add_row("samples per prompt", f"{b['samples']} ({'one call with n' if b['use_n'] else 'one call each'})")
    table.add_row("prices", Text(b["prices"]))
    table.add_row("cost of one prompt", f"{usd(b['prompt_cost_expected'])} expected, {usd(b['prompt_cost_max'])} "
                  f"at most (max_tokens {b['max_tokens']})")
    table.add_row("run schedule", schedule_text(spec, b["run_pairs"], b["run_prompts"]))
    table.add_row("cost of the run", f"{usd(b['run_cost_expected'])} expected, {usd(b['run_cost_max'])} at most; "
                  f"cap max_cost_usd = ${spec.llm.max_cost_usd:g}")
    table.add_row("at the cap", Text(at_the_cap(spec, b)))
    if b["cached_input_price"] is not None:
        applies = ("the system message is cached" if b["prefix_cacheable"] else
                   f"no saving: the system message is under the {MIN_CACHED_PREFIX}-token minimum a cache needs")
        table.add_row("with a prompt cache", f"{usd(b['run_cost_cached_prefix'])} expected (cached input "
                      f"${b['cached_input_price'] * 1e6:g}/M tokens; {applies})")
    console.print(table)
    return b


def at_the_cap(spec: TaskSpec, bill: dict[str, Any]) -> str:
    """The dry run's words on the budget cap: what happens when the run reaches it, or that it fits."""
    words = cap_text(spec, bill)
    if bill["run_cost_expected"] is None:
        words = "cannot be checked: the cost is unknown"
    elif words is None:
        worst = bill["run_cost_max"]
        words = ("the whole schedule fits, even at most" if worst is not None and worst <= spec.llm.max_cost_usd
                 else "the expected bill fits; replies that all ran to max_tokens would reach the cap first")
    return words if is_llm(spec.llm.labeller) else f"with an LLM labeller at these prices: {words}"


def print_summary(batch: LabelBatch, console: Console) -> None:
    from rich.markup import escape
    from rich.table import Table
    from rich.text import Text

    c = batch.counts
    table = Table(title=escape(f"labels from {batch.labeller}"), show_header=False)
    for name, count in zip(LABEL_NAMES, c.final, strict=True):
        table.add_row(f"label {name}" + (", dropped" if name.startswith("3") else ""), str(count))
    # a label is what a predictor can fit on: incomparable pairs and pairs without a reply are dropped
    table.add_row("usable labels / dropped pairs", f"{batch.usable} / {c.pairs - batch.usable}")
    table.add_row("ties broken at random", str(c.ties))
    if is_llm(batch.labeller):
        table.add_row("replies / unreadable replies", f"{c.replies} / {c.errors}")
        table.add_row("failed prompts / request errors", f"{c.failed_prompts} / {c.request_errors}")
        table.add_row("requests / retries / cache hits", f"{c.requests} / {c.retries} / {c.cache_hits}")
    if c.budget_skipped:
        table.add_row("prompts not sent (budget)", str(c.budget_skipped))
    if c.missing:
        table.add_row("pairs not in the replay file", str(c.missing))
    if is_llm(batch.labeller):
        table.add_row("tokens (prompt / completion)", f"{batch.prompt_tokens} / {batch.completion_tokens}")
        table.add_row("cost", usd(batch.cost_usd))
    if c.cache_hits:
        table.add_row("paid earlier (cache hits)", usd(batch.cached_cost_usd))
    if batch.agreement is not None:
        table.add_row("agreement with the scripted teacher", f"{batch.agreement:.1%} of {batch.agreement_pairs} pairs")
    console.print(table)
    for note in batch.notes:
        console.print(Text("note", style="yellow") + Text(f": {note}"), soft_wrap=True)


def usd(x: float | None) -> str:
    """Dollars, or "unknown" when the model has no price: never a made-up $0.0000."""
    return "unknown" if x is None else f"${x:.4f}"


def failure_reason(batch: LabelBatch) -> str:
    """Why no pair got a usable label, in one line: counts and the last error type, never request details."""
    c = batch.counts
    parts = []
    if c.failed_prompts:
        parts.append(f"{c.failed_prompts} prompt(s) failed")
    if c.request_errors:
        parts.append(f"{c.request_errors} request error(s)" + (f" (last: {batch.last_error})" if batch.last_error
                                                               else ""))
    if c.errors:
        parts.append(f"{c.errors} of {c.replies} replies unreadable")
    if c.budget_skipped:
        parts.append(f"{c.budget_skipped} prompt(s) not sent (budget cap max_cost_usd reached)")
    if c.final[3]:
        parts.append(f"{c.final[3]} pair(s) judged incomparable (label 3)")
    if c.missing:
        parts.append(f"{c.missing} pair(s) not in the replay file")
    return f"no usable label for any of {c.pairs} pairs: " + ("; ".join(parts) or "no labeller output")


def run_label(spec: TaskSpec, segments_path: str | Path, out_path: str | Path, console: Console) -> LabelBatch:
    """Label a saved pair file with the configured labeller and write the labelled file atomically.

    With ``on_budget = "stop"`` a run that hits the cap still writes what it has; the returned batch then
    has ``budget_hit`` set (the caller decides the exit code).  No usable label at all: ``LabellingFailed``
    and nothing written.  An unwritable ``out_path`` is a ``SpecError`` before any labelling."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.text import Text

    out_path = check_writable(out_path, "--out")  # before anything is paid for
    pairs = PairSet.load(segments_path)
    if len(pairs) == 0:
        raise SpecError(segments_path, "--segments", "holds no pairs")
    labeller = make_labeller(spec)
    llm = is_llm(spec.llm.labeller)
    unit = "prompts" if llm else "pairs"
    with Progress(TextColumn("[bold]labelling[/bold]"), BarColumn(), MofNCompleteColumn(),
                  TextColumn(unit), TimeElapsedColumn(), console=console, transient=False) as progress:
        task = progress.add_task("label", total=None)
        context = LabelContext(progress=lambda done, total: progress.update(task, completed=done, total=total))
        batch = labeller.label(pairs, context)
    print_summary(batch, console)
    if batch.usable == 0:
        raise LabellingFailed(f"{failure_reason(batch)}; nothing written to {out_path}")
    labelled = batch.apply(pairs)
    try:
        labelled.save(out_path)
    except OSError as exc:
        cached = "; labels are cached; rerun with a writable --out to get them at no cost" if llm else ""
        raise SpecError(out_path, "--out", f"cannot write the labels ({exc.strerror or type(exc).__name__})"
                        + cached) from None
    console.print(Text(f"wrote {len(labelled)} pairs to {out_path}: {batch.usable} usable labels, "
                       f"{len(labelled) - batch.usable} dropped"), soft_wrap=True)
    return batch
