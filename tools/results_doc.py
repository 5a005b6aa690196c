"""A results page from a report: the page's hand-written preamble kept, the report below it.

    craft run RECIPE --out docs/results
    craft run RECIPE --dry-run --json > plan.json
    python tools/results_doc.py docs/results docs/results.md [--plan plan.json] [--by part]
        [--leave-out HEADING ...]

``docs/results.md`` (PAGE) is its preamble, the line ``---``, then the report: everything after
the first line that is exactly ``---`` is replaced by REPORT_DIR's ``report.md``, its title
dropped (the page has its own) and every relative link or image that names a file of REPORT_DIR
pointed there (``![torque traces](torque.png)`` -> ``](results/torque.png)`` for REPORT_DIR
``docs/results`` beside the page). With ``--plan``, the preamble's cost table (the lines between
``<!-- cost table -->`` and ``<!-- /cost table -->``) is replaced by ``tools/cost_table.py``'s
table of that dry run (``--by``: its grouping). The page must have the line ``---``, and with
``--plan`` both markers; the page is rewritten only when all of it could be made.
``--leave-out HEADING`` (repeatable; the start of a ``## `` heading, e.g. ``Trials``): that
section of the report keeps its heading and, in place of its body, a line linking it in the
full report (REPORT_DIR's ``report.md``) with the count of its table rows and list items; a
long run's per-result sections (``Trials``, ``Task progress``) would otherwise make the page
hundreds of KB (the protocol's 228 evaluations so far: a 130 KB report, a 47 KB page without
``Trials``, ``Task progress`` and ``Checkpoints``). A heading it names that the report lacks
is an error.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import sys
from pathlib import Path
from types import ModuleType

RULE = "---"
COST_START, COST_END = "<!-- cost table -->", "<!-- /cost table -->"
LINK = re.compile(r"(\]\()([^)\s]+)(\))")  # ](target) of a Markdown link or image


def report_body(report_md: str, report_dir: Path, page_dir: Path) -> str:
    """``report_md`` without its first ``# `` title, its relative links to files of
    ``report_dir`` written relative to ``page_dir``."""
    lines = report_md.splitlines()
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    prefix = Path(os.path.relpath(report_dir, page_dir))

    def relink(m: re.Match) -> str:
        target = m.group(2)
        if "://" in target or target.startswith(("#", "/")) or not (report_dir / target).exists():
            return m.group(0)
        return f"{m.group(1)}{(prefix / target).as_posix()}{m.group(3)}"

    return "\n".join(LINK.sub(relink, line) for line in lines).strip("\n") + "\n"


def leave_out(body: str, headings: list[str], full: str) -> str:
    """``body`` with each ``## `` section whose heading starts with one of ``headings`` cut to
    its heading and a line pointing at ``full`` (the full report's path from the page)."""
    out: list[str] = []
    used: set[str] = set()
    cutting = False
    rows = 0

    def pointer() -> None:
        text = (f"Left out here ({rows} rows and items): see the full report, "
                f"[{Path(full).name}]({full}).")
        out.extend(["", text, ""])

    for line in body.splitlines():
        if line.startswith("## "):
            if cutting:
                pointer()
            named = [h for h in headings if line[3:].startswith(h)]
            used.update(named)
            cutting, rows = bool(named), 0
            out.append(line)
            continue
        if not cutting:
            out.append(line)
        elif line.startswith("|"):  # a table's line; its separator follows its header
            rows += -1 if set(line) <= set("|-: ") else 1
        elif line.startswith("- "):  # a list's item
            rows += 1
    if cutting:
        pointer()
    missing = [h for h in headings if h not in used]
    if missing:
        raise SystemExit(f"--leave-out {missing[0]!r}: the report has no section whose heading "
                         "starts so")
    return "\n".join(out).strip("\n") + "\n"


def with_cost_table(preamble: str, table: str) -> str:
    """``preamble`` with the lines between the cost-table markers replaced by ``table``."""
    lines = preamble.splitlines()
    try:
        start, end = lines.index(COST_START), lines.index(COST_END)
    except ValueError:
        raise SystemExit(f"--plan: the page has no cost table to replace: put the lines "
                         f"{COST_START!r} and {COST_END!r} where it goes") from None
    if end < start:
        raise SystemExit(f"{COST_END!r} comes before {COST_START!r}")
    return "\n".join([*lines[:start + 1], table.strip("\n"), *lines[end:]]) + "\n"


def page(old: str, report_md: str, report_dir: Path, page_dir: Path,
         cost_table: str | None = None, left_out: list[str] | None = None) -> str:
    """The new page: ``old``'s preamble (its cost table replaced if given), the rule, the
    report (the sections ``left_out`` names cut to a pointer at the full report)."""
    lines = old.splitlines()
    if RULE not in lines:
        raise SystemExit(f"the page has no line {RULE!r} between its preamble and the report")
    preamble = "\n".join(lines[:lines.index(RULE)]) + "\n"
    if cost_table is not None:
        preamble = with_cost_table(preamble, cost_table)
    body = report_body(report_md, report_dir, page_dir)
    if left_out:
        full = (Path(os.path.relpath(report_dir, page_dir)) / "report.md").as_posix()
        body = leave_out(body, left_out, full)
    return preamble.rstrip("\n") + f"\n\n{RULE}\n\n" + body


def _cost_table() -> ModuleType:
    """``tools/cost_table.py`` (the tools are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location("cost_table",
                                                  Path(__file__).with_name("cost_table.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("report_dir", type=Path, help="the report's files (craft run --out)")
    parser.add_argument("page", type=Path, help="the results page to rewrite")
    parser.add_argument("--plan", type=Path, default=None,
                        help="a dry run's JSON (craft run RECIPE --dry-run --json): its cost "
                        "table goes between the page's markers")
    parser.add_argument("--by", choices=("part", "stage", "both"), default="part")
    parser.add_argument("--leave-out", action="append", default=[], metavar="HEADING",
                        help="a report section (the start of its heading) to link, not copy")
    args = parser.parse_args(argv)
    report_md = args.report_dir / "report.md"
    if not report_md.is_file():
        raise SystemExit(f"{args.report_dir}: no report.md (craft run RECIPE --out "
                         f"{args.report_dir} writes it)")
    table = None
    if args.plan is not None:
        costs = _cost_table()
        try:
            steps = costs.load_steps(args.plan)
        except ValueError as e:
            raise SystemExit(f"--plan {e}") from None
        table = costs.markdown(costs.rows(steps, args.by), args.by)
    new = page(args.page.read_text(), report_md.read_text(), args.report_dir,
               args.page.parent, table, args.leave_out)
    args.page.write_text(new)
    print(f"{args.page}: the preamble kept, {report_md} below it", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
