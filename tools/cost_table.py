"""What a recipe's run cost, per part and stage, from its dry run: the Markdown table a
results page quotes.

    craft run RECIPE --dry-run --json > plan.json
    python tools/cost_table.py plan.json [--by part|stage|both]

A row per recipe part (a suite's member recipe; ``--by stage``: per stage name; ``both``: per
part and stage): its stages (built of planned), the stage time (each built stage's own build
time, summed; its manifest's ``wall_s``), the wall time (the union of their build intervals:
stages that ran side by side count once; a run resumed over several sessions is not one
calendar span) and the CPU time (``cpu_s``: what the stages ran, not their waits beside other
work or while stopped; "(n of m)" where only n of the m built stages recorded it, those built
before it was kept having none). A last row sums the run. A step counts as built where the cache holds its
record: a hit, or a step skipped because what reads it is cached, whose manifest a bundle kept
(`craft cache pack`). Stages not built yet count in "planned" only, so the table of an
unfinished run says how much is left; where the dry run costed them (``estimate_s``,
``craft_cli.estimate``: the CPU time of the cached stages like them), a last column sums that
estimate: "~6.2 h (40 of 45)" where 5 of the 45 a run would build have nothing cached alike.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, NamedTuple

from craft_cli.cache.files import busy_seconds


def load_steps(path: Path) -> list[dict[str, Any]]:
    """The steps of the dry run's JSON at ``path``; ValueError naming the file when it is not
    one."""
    try:
        steps = json.loads(path.read_text())["steps"]
        if not isinstance(steps, list):
            raise TypeError(f"'steps' is a {type(steps).__name__}, not a list")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a dry run's JSON ({e})") from None
    return steps


def group_of(step: dict[str, Any], by: str) -> str:
    part = step.get("part") or "(the recipe's own)"
    return {"part": part, "stage": step["stage"], "both": f"{part} · {step['stage']}"}[by]


class Row(NamedTuple):
    group: str
    built: int
    planned: int
    stage_s: float
    wall_s: float
    cpu_s: float
    with_cpu: int  # built stages that recorded their CPU time
    left: int  # stages a run would build
    estimate_s: float  # their estimated CPU time
    costed: int  # those the estimate covers


def rows(steps: list[dict[str, Any]], by: str) -> list[Row]:
    """A :class:`Row` per group in the plan's order, then the total."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for s in steps:
        groups.setdefault(group_of(s, by), []).append(s)

    def row(name: str, members: list[dict[str, Any]]) -> Row:
        built = [s for s in members if s.get("wall_s") is not None]  # a hit, or its record
        cpu = [float(s["cpu_s"]) for s in built if s.get("cpu_s") is not None]
        left = [s for s in members if s.get("runs")]
        costed = [float(s["estimate_s"]) for s in left if s.get("estimate_s") is not None]
        return Row(name, len(built), len(members), sum(float(s["wall_s"]) for s in built),
                   busy_seconds(tuple(s["span"]) for s in built if s.get("span")), sum(cpu),
                   len(cpu), len(left), sum(costed), len(costed))
    return [*(row(n, m) for n, m in groups.items()), row("all", steps)]


def _duration(seconds: float) -> str:
    """A table's coarse duration: ``45 s``, ``13 min``, ``2.5 h`` (the console's
    ``craft_cli.console.duration`` gives minutes and seconds, too fine for a table)."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def markdown(table: list[Row], by: str) -> str:
    head = {"part": "part", "stage": "stage", "both": "part · stage"}[by]
    estimated = any(row.costed for row in table)  # a dry run that costed what is left
    out = [f"| {head} | stages built / planned | stage time | wall time | CPU time |"
           + (" left: estimated CPU |" if estimated else ""),
           "|---|---|---|---|---|" + ("---|" if estimated else "")]
    for name, built, planned, stage_s, wall_s, cpu_s, with_cpu, left, est_s, costed in table:
        label = f"**{name}**" if name == "all" else name
        cpu = "—" if not with_cpu else _duration(cpu_s) + (
            f" ({with_cpu} of {built})" if with_cpu < built else "")
        more = "" if not estimated else " — |" if not costed else (
            f" ~{_duration(est_s)}" + (f" ({costed} of {left})" if costed < left else "") + " |")
        out.append(f"| {label} | {built} / {planned} | {_duration(stage_s)} | "
                   f"{_duration(wall_s)} | {cpu} |{more}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("plan", type=Path, help="craft run RECIPE --dry-run --json's output")
    parser.add_argument("--by", choices=("part", "stage", "both"), default="part")
    args = parser.parse_args(argv)
    try:
        steps = load_steps(args.plan)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(markdown(rows(steps, args.by), args.by))
    return 0


if __name__ == "__main__":
    sys.exit(main())
