"""The docs' generated tables (`<!-- lapp report ARGS -->` blocks): `make docs` rewrites a stale one, the
check names it, and every block in README.md and docs/ is what `lapp report ARGS --markdown` prints now."""

from __future__ import annotations

import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from lapp_cli.spec.errors import SpecError
from lapp_cli.sweep.docs_tables import blocks, check, rewrite
from tests.conftest import LAPP, ROOT

pytestmark = pytest.mark.e2e


PAGE = """# Plane

Some prose the tool never touches.

<!-- lapp report results/plane --metric velocity_tracking -->
| task | setting | velocity_error |
|---|---|---|
| plane | lapp | 0.5 ± 0.1 |
<!-- end lapp report -->

More prose | with a pipe.
"""


def report_markdown(args: str) -> str:
    out = subprocess.run([LAPP, "report", *shlex.split(args), "--markdown"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout


def module(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "lapp_cli.sweep.docs_tables", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def test_a_stale_block_fails_the_check_and_the_rewrite_fills_it_with_the_report(tmp_path: Path) -> None:
    page = tmp_path / "plane.md"
    page.write_text(PAGE, encoding="utf-8")
    page.chmod(0o644)
    assert check(page, ROOT) == [f"{page}:5: the table under 'lapp report results/plane --metric velocity_tracking' "
                                 "is not what the report prints now: run make docs"]
    stale = module("--check", str(page))
    assert stale.returncode == 1 and f"{page}:5:" in stale.stderr
    assert rewrite(page, ROOT) is True
    text = page.read_text(encoding="utf-8")
    table = report_markdown("results/plane --metric velocity_tracking")
    assert text == PAGE.split("| task |")[0] + "\n" + table + "\n" + "<!-- end lapp report -->" + PAGE.split(
        "<!-- end lapp report -->")[1]
    assert "| velocity error (m/s) | forward velocity (m/s) |" in text and "0.5 ± 0.1" not in text
    assert check(page, ROOT) == [] and module("--check", str(page)).returncode == 0
    assert rewrite(page, ROOT) is False  # a fresh page is left as it is
    assert page.stat().st_mode & 0o777 == 0o644


@pytest.mark.parametrize(("body", "message"), [
    ("<!-- lapp report results/plane -->\n| x |\n", "line 1: a '<!-- lapp report ARGS -->' block needs its own"),
    ("<!-- lapp report results/plane --json -->\n<!-- end lapp report -->\n", "--json makes no docs table"),
    ("<!-- lapp report results/nowhere -->\n<!-- end lapp report -->\n", "not a sweep folder"),
])
def test_a_bad_block_is_one_line_naming_the_page_and_line(tmp_path: Path, body: str, message: str) -> None:
    page = tmp_path / "bad.md"
    page.write_text(body, encoding="utf-8")
    with pytest.raises(SpecError, match="bad.md") as err:
        check(page, ROOT)
    assert message in str(err.value)
    out = module("--check", str(page))
    assert out.returncode == 2 and "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_every_generated_table_in_the_docs_is_what_lapp_report_prints_now() -> None:
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("**/*.md"))]
    stale = []
    for page in pages:
        for block in blocks(page.read_text(encoding="utf-8"), page):
            if block.body.strip("\n") != report_markdown(block.args).strip("\n"):
                stale.append(f"{page.relative_to(ROOT)}:{block.line} (lapp report {block.args}): run make docs")
    assert stale == []
