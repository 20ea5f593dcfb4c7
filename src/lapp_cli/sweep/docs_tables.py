"""Tables in the docs that cannot drift from the kept results: blocks that `lapp report` writes.

A Markdown page holds a generated block as

    <!-- lapp report results/plane --metric velocity_tracking,gait -->
    (what `lapp report results/plane --metric velocity_tracking,gait --markdown` prints)
    <!-- end lapp report -->

The words after ``lapp report`` are the report's arguments, folders relative to the repository root.
``rewrite`` fills every block of a file from the sweep folders' JSON (no simulation), ``check`` names each
stale one.  ``python -m lapp_cli.sweep.docs_tables [--check] [--root DIR] FILE...`` (``make docs``) runs
them over pages.
"""

from __future__ import annotations

import argparse
import re
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

from lapp_cli.io import atomic_write_text
from lapp_cli.spec.errors import SpecError, error_line
from lapp_cli.sweep.report import choose_metrics, load_summary, markdown, requested

BLOCK = re.compile(r"^<!-- lapp report (?P<args>[^\n]*?) -->\n(?P<body>.*?)^<!-- end lapp report -->$",
                   re.MULTILINE | re.DOTALL)
OPENING = re.compile(r"^<!-- lapp report\b", re.MULTILINE)


@dataclass(frozen=True)
class Block:
    args: str  # as written in the opening marker
    line: int  # of the opening marker, from 1
    start: int  # offsets of the body in the page
    end: int
    body: str


def blocks(text: str, path: Path) -> list[Block]:
    """The generated blocks of a page; SpecError for an opening marker without its end marker."""
    found = [Block(m["args"], text.count("\n", 0, m.start()) + 1, m.start("body"), m.end("body"), m["body"])
             for m in BLOCK.finditer(text)]
    opened = {text.count("\n", 0, m.start()) + 1 for m in OPENING.finditer(text)}
    unclosed = sorted(opened - {b.line for b in found})
    if unclosed:
        raise SpecError(path, None, f"line {unclosed[0]}: a '<!-- lapp report ARGS -->' block needs its own "
                        "'<!-- end lapp report -->' line after it")
    return found


@dataclass(frozen=True)
class Args:
    folders: list[str]
    metric: str | None
    checkpoints: bool


def parse(args: str, where: str) -> Args:
    """A block's words as `lapp report`'s table arguments: folders, --metric a,b and --checkpoints."""
    try:
        words = shlex.split(args)
    except ValueError as exc:
        raise SpecError(None, None, f"{where}: cannot read 'lapp report {args}' ({exc})") from None
    folders: list[str] = []
    metric: str | None = None
    checkpoints = False
    while words:
        word = words.pop(0)
        if word == "--checkpoints":
            checkpoints = True
        elif word == "--metric" and words:
            metric = words.pop(0)
        elif word.startswith("--metric="):
            metric = word.removeprefix("--metric=")
        elif word.startswith("-"):
            raise SpecError(None, None, f"{where}: 'lapp report {args}': {word} makes no docs table (a block takes "
                            "sweep folders, --metric a,b and --checkpoints)")
        else:
            folders.append(word)
    if not folders:
        raise SpecError(None, None, f"{where}: 'lapp report {args}' names no sweep folder")
    return Args(folders, metric, checkpoints)


def render(args: str, root: Path, where: str = "") -> str:
    """What `lapp report ARGS --markdown` prints when run in ``root``."""
    ns = parse(args, where)
    try:
        summary = load_summary([Path(f) for f in ns.folders], requested(ns.metric), root=root)
        return markdown(summary, choose_metrics(summary, ns.metric), checkpoints=ns.checkpoints)
    except SpecError as exc:
        raise SpecError(None, None, f"{where}: 'lapp report {args}': {exc.lines()[0]}") from None


def _fill(body: str) -> str:
    return f"\n{body}\n"  # blank lines around the table, so no renderer joins it to the markers


def _same(block: Block, table: str) -> bool:
    return block.body.strip("\n") == table.strip("\n")


def _read(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecError(path, None, f"cannot read the page ({type(exc).__name__})") from None


def rewrite(path: Path, root: Path) -> bool:
    """Fill every block of ``path`` from its report; whether the file changed."""
    text = _read(path)
    out, last = [], 0
    for block in blocks(text, path):
        out += [text[last:block.start], _fill(render(block.args, root, f"{path}:{block.line}"))]
        last = block.end
    new = "".join([*out, text[last:]])
    if new == text:
        return False
    mode = path.stat().st_mode & 0o777
    atomic_write_text(path, new)
    path.chmod(mode)  # a page keeps its mode (the atomic write makes a private file)
    return True


def check(path: Path, root: Path) -> list[str]:
    """One line per block of ``path`` whose table is not what its report prints now."""
    text = _read(path)
    return [f"{path}:{b.line}: the table under 'lapp report {b.args}' is not what the report prints now: run "
            "make docs" for b in blocks(text, path) if not _same(b, render(b.args, root, f"{path}:{b.line}"))]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lapp_cli.sweep.docs_tables",
                                     description="Fill (or --check) the `lapp report` blocks of Markdown pages.")
    parser.add_argument("files", nargs="*", type=Path, help="Markdown pages (default: README.md, docs/**/*.md)")
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 naming each stale block")
    parser.add_argument("--root", type=Path, default=Path.cwd(), help="where the blocks' folders are (default: .)")
    ns = parser.parse_args(argv)
    files = ns.files or [p for p in [ns.root / "README.md", *sorted((ns.root / "docs").glob("**/*.md"))]
                         if p.is_file()]
    try:
        if ns.check:
            stale = [line for f in files for line in check(f, ns.root)]
            for line in stale:
                print(line, file=sys.stderr)
            return 1 if stale else 0
        changed = [f for f in files if rewrite(f, ns.root)]
        print(f"{len(changed)} of {len(files)} pages rewritten" + (f": {', '.join(map(str, changed))}"
                                                                      if changed else ""))
        return 0
    except SpecError as exc:
        for line in exc.lines():  # as the CLI prints them
            error_line(line)
        return 2


if __name__ == "__main__":
    sys.exit(main())
