"""A results page from a report: the page's hand-written preamble kept, the report below it.

    craft run RECIPE --out docs/results
    craft run RECIPE --dry-run --json > plan.json
    python tools/results_doc.py docs/results docs/results.md [--plan plan.json] [--by part]

``docs/results.md`` (PAGE) is its preamble, the line ``---``, then the report: everything after
the first line that is exactly ``---`` is replaced by REPORT_DIR's ``report.md``, its title
dropped (the page has its own) and every relative link or image that names a file of REPORT_DIR
pointed there (``![torque traces](torque.png)`` -> ``](results/torque.png)`` for REPORT_DIR
``docs/results`` beside the page). With ``--plan``, the preamble's cost table (the lines between
``<!-- cost table -->`` and ``<!-- /cost table -->``) is replaced by ``tools/cost_table.py``'s
table of that dry run (``--by``: its grouping). The page must have the line ``---``, and with
``--plan`` both markers; the page is rewritten only when all of it could be made.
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
         cost_table: str | None = None) -> str:
    """The new page: ``old``'s preamble (its cost table replaced if given), the rule, the
    report."""
    lines = old.splitlines()
    if RULE not in lines:
        raise SystemExit(f"the page has no line {RULE!r} between its preamble and the report")
    preamble = "\n".join(lines[:lines.index(RULE)]) + "\n"
    if cost_table is not None:
        preamble = with_cost_table(preamble, cost_table)
    return (preamble.rstrip("\n") + f"\n\n{RULE}\n\n"
            + report_body(report_md, report_dir, page_dir))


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
               args.page.parent, table)
    args.page.write_text(new)
    print(f"{args.page}: the preamble kept, {report_md} below it", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
