"""``tools/results_doc.py``: a results page rebuilt from a report keeps its hand-written
preamble, takes the report below its rule with the figures' links pointed at the report's
directory, and puts a dry run's cost table between its markers; a page it cannot rebuild is left
as it was."""

from __future__ import annotations

import json

import pytest
from tools_support import load_tool

PAGE = """# Results

What ran, by hand.

<!-- cost table -->
old table
<!-- /cost table -->

---

old report
"""
REPORT = """# the report's own title

## Table I

![torque traces](torque.png) and [the cells](cells.json), [a site](https://example.org),
[a section](#table-i), [gone](missing.png)

## Trials (every trial)

| trial | success |
|---|---|
| 3000 | yes |
| 3001 | no |

- a note on trial 3001

## Reading

the end
"""


@pytest.fixture
def layout(tmp_path):
    report = tmp_path / "docs" / "results"
    report.mkdir(parents=True)
    (report / "report.md").write_text(REPORT)
    (report / "torque.png").write_bytes(b"png")
    (report / "cells.json").write_text("[]")
    page = tmp_path / "docs" / "results.md"
    page.write_text(PAGE)
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"steps": [
        {"id": "collect x", "stage": "collect", "wall_s": 120.0, "span": [0.0, 120.0]},
        {"id": "eval x", "stage": "eval", "wall_s": None, "span": None}]}))
    return report, page, plan


def test_the_page_keeps_its_preamble_and_takes_the_report(layout) -> None:
    report, page, plan = layout
    tool = load_tool("results_doc")
    assert tool.main([str(report), str(page), "--plan", str(plan), "--by", "stage"]) == 0
    text = page.read_text()
    preamble, body = text.split("\n---\n")
    assert preamble.startswith("# Results\n\nWhat ran, by hand.") and "old" not in text
    assert "| collect | 1 / 1 | 2 min | 2 min |" in preamble
    assert "| eval | 0 / 1 |" in preamble and "<!-- /cost table -->" in preamble
    assert "the report's own title" not in body and "## Table I" in body
    assert "](results/torque.png)" in body and "](results/cells.json)" in body
    assert "](https://example.org)" in body and "](#table-i)" in body
    assert "](missing.png)" in body  # not a file of the report: left alone
    assert tool.main([str(report), str(page), "--plan", str(plan), "--by", "stage"]) == 0
    assert page.read_text() == text  # again: the same page


def test_a_page_it_cannot_rebuild_is_left_as_it_was(layout) -> None:
    report, page, plan = layout
    tool = load_tool("results_doc")
    page.write_text(PAGE.replace("<!-- /cost table -->\n", ""))
    before = page.read_text()
    with pytest.raises(SystemExit, match="no cost table to replace"):
        tool.main([str(report), str(page), "--plan", str(plan)])
    page.write_text(PAGE.replace("\n---\n", "\n"))
    with pytest.raises(SystemExit, match="no line '---'"):
        tool.main([str(report), str(page)])
    assert page.read_text() == PAGE.replace("\n---\n", "\n")
    with pytest.raises(SystemExit, match="no report.md"):
        tool.main([str(page.parent), str(page)])
    plan.write_text("{}")
    page.write_text(before)
    with pytest.raises(SystemExit, match="not a dry run's JSON"):
        tool.main([str(report), str(page), "--plan", str(plan)])
    assert page.read_text() == before


def test_a_long_section_is_left_out_with_a_pointer_at_the_full_report(layout) -> None:
    report, page, _ = layout
    tool = load_tool("results_doc")
    assert tool.main([str(report), str(page), "--leave-out", "Trials"]) == 0
    body = page.read_text().split("\n---\n")[1]
    assert "## Trials (every trial)" in body and "| 3000 | yes |" not in body
    assert ("Left out here (3 rows and items): see the full report, [report.md](results/report.md)."
            in body)
    assert "## Reading\n\nthe end" in body and "](results/torque.png)" in body
    before = page.read_text()
    with pytest.raises(SystemExit, match="no section whose heading starts so"):
        tool.main([str(report), str(page), "--leave-out", "Tables"])
    assert page.read_text() == before
