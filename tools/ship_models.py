"""Ship a run's policies: each one's held-out evaluation exported into ``models/``.

    python tools/ship_models.py REPORT_ARTIFACT [--out models] [--policy flow]
        [--variants base craft] [--seed 0] [--budget-mb 80] [--cache-dir .craft]

For every evaluation the report read (its manifest's inputs) that rolled out a final policy of
``--policy`` and one of ``--variants`` at training seed ``--seed`` on the held-out nominal
scenes, ``craft export policy EVAL --slim`` into ``OUT/<task>-<policy>-<variant>`` (the weights,
config and summaries, and ``execution.json``: how it was rolled out, so ``craft eval
OUT/<name> --trials N --seed S`` is that evaluation again). Prints a row per export (its
successes as the report recorded them, its size) and refuses, exit 1, when ``OUT`` would hold
more than ``--budget-mb``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any


def picks(report: Path, cache: Path, policy: str, variants: list[str],
          seed: int) -> list[tuple[str, Path, dict[str, Any]]]:
    """(name, eval artifact, its results.json) of each evaluation to ship, sorted by name."""
    manifest = json.loads((report / "manifest.json").read_text())
    found: dict[str, tuple[str, Path, dict[str, Any]]] = {}
    for entry in manifest["inputs"]["results"]:
        art = cache / entry["path"]
        results = json.loads((art / "results.json").read_text())
        config = json.loads((art / "manifest.json").read_text()).get("config", {})
        checkpoint = results.get("checkpoint") or {}
        if (results.get("split", "eval") != "eval" or results.get("variant") != "nominal"
                or results.get("policy") != policy
                or results.get("train_variant") not in variants
                or checkpoint.get("seed") != seed or config.get("snapshot")):
            continue
        name = f"{results['task']}-{policy}-{results['train_variant']}"
        if name in found:
            raise SystemExit(f"two evaluations would ship as {name}: {found[name][1]} and {art}")
        found[name] = (name, art, results)
    return [found[k] for k in sorted(found)]


def size_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("report", type=Path)
    parser.add_argument("--out", type=Path, default=Path("models"))
    parser.add_argument("--policy", default="flow")
    parser.add_argument("--variants", nargs="+", default=["base", "craft"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--budget-mb", type=float, default=80.0)
    parser.add_argument("--cache-dir", type=Path, default=Path(".craft"))
    args = parser.parse_args()
    chosen = picks(args.report, args.cache_dir, args.policy, args.variants, args.seed)
    if not chosen:
        raise SystemExit(f"{args.report}: no evaluation of {args.policy} "
                         f"{'/'.join(args.variants)} seed {args.seed} on held-out nominal scenes")
    for name, art, results in chosen:
        subprocess.run([sys.executable, "-m", "craft_cli", "export", "policy", str(art),
                        "--out", str(args.out / name), "--slim", "--force",
                        "--cache-dir", str(args.cache_dir)], check=True,
                       stdout=subprocess.DEVNULL)
        print(f"{name:<40} {results['successes']:>3}/{results['trials']:<3} "
              f"first seed {results['seeds'][0]:<6} {size_mb(args.out / name):6.1f} MB  "
              f"(eval {art.name})")
    total = size_mb(args.out)
    print(f"{args.out}: {total:.1f} MB in all (budget {args.budget_mb:g} MB)")
    if total > args.budget_mb:
        raise SystemExit(f"{args.out} holds {total:.1f} MB, over the {args.budget_mb:g} MB budget")


if __name__ == "__main__":
    main()
