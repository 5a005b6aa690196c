"""How well ``craft run --dry-run``'s estimate (``craft_cli/estimate.py``) foretells a run: the
last N stages the cache built (by their build's start) are taken as not built yet, costed
from the others, and their estimate set against the CPU time they took, per stage.

    python tools/estimate_check.py RECIPE [--last 60] [--cache-dir DIR]

Only stages whose manifests record their CPU time are held out. A ratio above 1: the estimate
runs high (the rates it drew on were slower than these builds).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path


def check(statuses: list, last: int) -> tuple[float | None, dict[str, tuple[int, float, float]],
                                               int]:
    """(the held-out builds' first start [POSIX s], per stage (costed, estimated CPU s, their
    CPU s), the held-out steps with nothing cached alike)."""
    from craft_cli.estimate import estimate

    built = sorted((s for s in statuses if s.hit and s.cpu_s is not None and s.span),
                   key=lambda s: s.span[0])[-last:]
    held = {s.step.id for s in built}
    masked = [dataclasses.replace(s, hit=False, wall_s=None, cpu_s=None, span=None, needed=True)
              if s.step.id in held else s for s in statuses]
    left = estimate(masked)
    out: dict[str, tuple[int, float, float]] = {}
    for s in built:
        if s.step.id in left.per_step:
            n, est, actual = out.get(s.step.stage, (0, 0.0, 0.0))
            out[s.step.stage] = (n + 1, est + left.per_step[s.step.id], actual + s.cpu_s)
    missing = len(left.uncosted & held)
    return (built[0].span[0] if built else None), out, missing


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("recipe", type=Path)
    parser.add_argument("--last", type=int, default=60, help="the stages held out")
    parser.add_argument("--cache-dir", type=Path, default=None)
    args = parser.parse_args(argv)

    from craft_cli import pipeline, recipe_suite
    from craft_cli.api import cache_root
    from craft_cli.cache.store import Cache

    plan = recipe_suite.plan(recipe_suite.load(args.recipe))
    statuses = pipeline.status(plan, Cache(cache_root(args.cache_dir)), why=False)
    since, per_stage, missing = check(statuses, args.last)
    if since is None:
        print("no cached stage of the recipe records its CPU time", file=sys.stderr)
        return 1
    start = time.strftime("%Y-%m-%d %H:%M", time.gmtime(since))
    print(f"the last {args.last} stages built (since {start} UTC), costed from the others:")
    for stage, (n, est, actual) in per_stage.items():
        print(f"  {stage}: {n} stages, estimated {est / 60:.1f} min of CPU, took "
              f"{actual / 60:.1f} min ({est / actual:.2f}x)")
    if missing:
        print(f"  {missing} with nothing else cached alike: not costed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
