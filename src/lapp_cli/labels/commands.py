"""What ``lapp label`` does: a no-network dry run of the first prompt, and labelling a saved pair file."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lapp_cli.labels import LabelBatch, LabelContext, is_llm, make_labeller
from lapp_cli.labels.base import LABEL_NAMES
from lapp_cli.pairs import PairSet
from lapp_cli.prompts import REFERENCE_MODEL, PromptBuilder, count_tokens, reply_example
from lapp_cli.segments import buffer_for

if TYPE_CHECKING:
    from rich.console import Console

    from lapp_cli.spec.models import TaskSpec


def rollout_pairs(spec: TaskSpec, num_pairs: int, seed: int | None = None) -> PairSet:
    """Pairs from a short rollout of the task's backend with a uniformly random policy."""
    import torch

    from backends import load_backend_class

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
    """Pairs a whole run labels: the initial set plus M*K pairs every M = relabel_interval iterations."""
    pref = spec.preference
    rounds = spec.train.iterations // pref.relabel_interval
    return pref.initial_pairs + rounds * pref.relabel_interval * pref.pairs_per_iteration


def run_label_dry_run(spec: TaskSpec, segments_path: str | Path | None, console: Console) -> dict[str, Any]:
    """Render the first prompt, show it, and print its token counts and the cost of one prompt and of a
    whole run. No network. Returns the numbers shown."""
    from rich.panel import Panel
    from rich.table import Table
    from rich.text import Text

    from lapp_cli.labels.cost import Pricing
    from lapp_cli.labels.llm import supports_n

    k = spec.prompt.pairs_per_prompt
    pairs = PairSet.load(segments_path) if segments_path else rollout_pairs(spec, k)
    if len(pairs) == 0:
        raise ValueError("no pairs to render (the segment file is empty)")
    first = pairs.subset(np.arange(min(k, len(pairs))))
    prompt = PromptBuilder(spec).prompts(first)[0]
    console.print(Panel(Text(prompt.system), title="system message", title_align="left"))
    console.print(Panel(Text(prompt.user), title=f"user message ({len(first)} pairs)", title_align="left"))

    llm = is_llm(spec.llm.labeller)
    model = spec.llm.labeller if llm else REFERENCE_MODEL
    tokens = count_tokens(model, prompt.messages)
    system_tokens = count_tokens(model, prompt.messages[:1])
    other_style = "verbose" if spec.prompt.serialization == "compact" else "compact"
    other_tokens = count_tokens(model, PromptBuilder(spec, style=other_style).prompts(first)[0].messages)
    per_pair = (tokens - system_tokens) / len(first)
    reply_tokens = count_tokens(model, [{"role": "assistant", "content": reply_example(k)}])
    samples, max_tokens = spec.llm.samples, spec.llm.max_tokens
    use_n = supports_n(model) if spec.llm.use_n is None else spec.llm.use_n
    pricing = Pricing(model, spec.llm)
    calls = 1 if use_n else samples
    expected = pricing.cost(calls * tokens, samples * reply_tokens)
    worst = pricing.estimate(tokens, samples, max_tokens, use_n)
    run_pairs = labelling_schedule(spec)
    run_prompts = math.ceil(run_pairs / k)

    def usd(x: float | None) -> str:
        return "unknown" if x is None else f"${x:.4f}"

    table = Table(title=f"dry run: {spec.task.name}", show_header=False)
    note = "" if llm else f" (labeller is {spec.llm.labeller!r}; counted as {REFERENCE_MODEL}, the paper's model)"
    table.add_row("model", model + note)
    table.add_row("serialization", spec.prompt.serialization)
    table.add_row("tokens per prompt", f"{tokens} (system {system_tokens})")
    table.add_row("tokens per pair", f"{per_pair:.0f} (user message / pairs)")
    table.add_row(f"tokens per prompt if {other_style}", str(other_tokens))
    table.add_row("samples per prompt", f"{samples} ({'one call with n' if use_n else 'one call each'})")
    table.add_row("prices", pricing.source)
    table.add_row("cost of one prompt", f"{usd(expected)} expected, {usd(worst)} at most (max_tokens {max_tokens})")
    table.add_row("run schedule", f"{run_pairs} pairs = {spec.preference.initial_pairs} initial + "
                  f"{spec.train.iterations // spec.preference.relabel_interval} rounds x "
                  f"{spec.preference.relabel_interval * spec.preference.pairs_per_iteration}; {run_prompts} prompts")
    run_expected = None if expected is None else expected * run_prompts
    run_worst = None if worst is None else worst * run_prompts
    table.add_row("cost of the run", f"{usd(run_expected)} expected, {usd(run_worst)} at most; "
                  f"cap max_cost_usd = ${spec.llm.max_cost_usd:g}")
    console.print(table)
    return {"model": model, "tokens_per_prompt": tokens, "system_tokens": system_tokens,
            "tokens_per_pair": per_pair, "other_style_tokens": other_tokens, "prompt_cost_expected": expected,
            "prompt_cost_max": worst, "run_pairs": run_pairs, "run_prompts": run_prompts,
            "run_cost_expected": run_expected, "run_cost_max": run_worst, "prices": pricing.source}


def print_summary(batch: LabelBatch, console: Console) -> None:
    from rich.table import Table

    c = batch.counts
    table = Table(title=f"labels from {batch.labeller}", show_header=False)
    for name, count in zip(LABEL_NAMES, c.final, strict=True):
        table.add_row(f"label {name}", str(count))
    table.add_row("pairs labelled / dropped", f"{c.pairs - c.dropped} / {c.dropped}")
    table.add_row("ties broken at random", str(c.ties))
    if is_llm(batch.labeller):
        table.add_row("replies / invalid replies", f"{c.replies} / {c.errors}")
        table.add_row("failed prompts / request errors", f"{c.failed_prompts} / {c.request_errors}")
        table.add_row("requests / retries / cache hits", f"{c.requests} / {c.retries} / {c.cache_hits}")
    if c.budget_skipped:
        table.add_row("prompts not sent (budget)", str(c.budget_skipped))
    if c.missing:
        table.add_row("pairs not in the replay file", str(c.missing))
    if is_llm(batch.labeller):
        table.add_row("tokens (prompt / completion)", f"{batch.prompt_tokens} / {batch.completion_tokens}")
        table.add_row("cost", "unknown" if batch.cost_usd is None else f"${batch.cost_usd:.4f}")
    if c.cache_hits:
        saved = "unknown" if batch.cached_cost_usd is None else f"${batch.cached_cost_usd:.4f}"
        table.add_row("paid earlier (cache hits)", saved)
    if batch.agreement is not None:
        table.add_row("agreement with the scripted teacher", f"{batch.agreement:.1%} of {batch.agreement_pairs} pairs")
    console.print(table)
    for note in batch.notes:
        console.print(f"[yellow]note[/yellow]: {note}", soft_wrap=True)


def run_label(spec: TaskSpec, segments_path: str | Path, out_path: str | Path, console: Console) -> LabelBatch:
    """Label a saved pair file with the configured labeller and write the labelled file atomically.

    With ``on_budget = "stop"`` a run that hits the cap still writes what it has; the returned batch then
    has ``budget_hit`` set (the caller decides the exit code)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from lapp_cli.labels.llm import BudgetExceeded

    pairs = PairSet.load(segments_path)
    labeller = make_labeller(spec)
    unit = "prompts" if is_llm(spec.llm.labeller) else "pairs"
    with Progress(TextColumn("[bold]labelling[/bold]"), BarColumn(), MofNCompleteColumn(),
                  TextColumn(unit), TimeElapsedColumn(), console=console, transient=False) as progress:
        task = progress.add_task("label", total=None)
        context = LabelContext(progress=lambda done, total: progress.update(task, completed=done, total=total))
        try:
            batch = labeller.label(pairs, context)
        except BudgetExceeded as exc:
            batch = exc.batch
    labelled = batch.apply(pairs)
    labelled.save(out_path)
    print_summary(batch, console)
    console.print(f"wrote {len(labelled)} pairs ({int(labelled.labelled.sum())} labelled) to {out_path}")
    return batch
