"""The cost of an evaluation trial now against an earlier commit's: one policy rolled out by
``craft eval`` of each commit's code, on the same scenes, in the same run.

    python benchmarks/eval_since.py [--rev d858140] [--checkpoint DIR] [--trials 4]
        [--repeats 2] [--json]

``--rev`` defaults to d858140, the stage code of the first measured protocol
(docs/results.md's "Where an evaluation's time goes" profiled its evaluation there).

1. A git worktree of REV in a temporary directory (this needs the repository's history).
2. A policy trained there by REV's own ``craft run`` (4 shaft_in_hole demos, 96 px cameras
   resized to 64, flow/base 300 steps): a checkpoint of REV's format, which today's code
   loads. How well it does the task does not matter here; both commits roll out the same
   checkpoint on the same scenes, so they simulate the same seconds.
3. ``stages.evaluate.run`` (what ``craft eval CHECKPOINT --workers 1`` runs, without the
   cache around it; REV's ``craft eval`` had no ``--videos``) by REV's code and by this
   checkout's, unfilmed (``videos = 0``) and with every trial filmed, the rows interleaved
   over ``--repeats`` passes. A row's simulated seconds are its trials'
   ``time_s`` summed, its wall seconds the stage's own ``wall_s`` (results.json: the trials,
   not the interpreter's start-up); the figures are the medians over the passes.
4. The same by this checkout for ``--checkpoint``, a policy of today's recipes (default: the
   shipped 96 px base, whose cameras are rendered at the size it reads, with end-effector
   actions): a trial as the protocol runs one now. Its trials end when they succeed, so it
   simulates fewer seconds; simulated seconds per wall second compare the rows.

``ratio``: a row's simulated seconds per wall second over REV's with its policy, filmed
alike.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPE = """name = "eval_since"
seed = 0
[collect]
task = "shaft_in_hole"
episodes = 4
camera_size = 96
workers = 1
[convert]
rate = 20
image_size = 64
[train]
policy = "flow"
variants = ["base"]
steps = 300
[eval]
variants = ["nominal"]
trials = 1
workers = 1
[report]
title = "eval_since"
"""


def _env(tree: Path) -> dict[str, str]:
    """The environment of a process that runs the code at ``tree`` (and no other checkout's:
    ``-m`` and ``-c`` put the working directory first on the path, so it is ``tree`` too)."""
    return {**os.environ, "PYTHONPATH": str(tree), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def craft(tree: Path, cache: Path, *args: str) -> subprocess.CompletedProcess:
    """``python -m craft_cli ARGS`` run from the source tree ``tree`` with its own cache."""
    env = {**_env(tree), "CRAFT_CACHE_DIR": str(cache)}
    done = subprocess.run([sys.executable, "-m", "craft_cli", *args], cwd=tree, env=env,
                          capture_output=True, text=True, check=False)
    if done.returncode:
        raise SystemExit(f"craft {' '.join(args)} at {tree} failed ({done.returncode}):\n"
                         f"{done.stderr[-3000:]}")
    return done


EVAL = ("import sys; from pathlib import Path; from stages.evaluate import EvalConfig, run; "
        "run(EvalConfig(trials=int(sys.argv[2]), videos=int(sys.argv[3])), "
        "{'checkpoint': Path(sys.argv[1])}, Path(sys.argv[4]), workers=1)")


def timed_eval(tree: Path, scratch: Path, checkpoint: Path, trials: int, videos: int) -> dict:
    """``stages.evaluate.run`` (what ``craft eval`` runs) of ``checkpoint`` by the code at
    ``tree``, one worker: simulated and wall seconds of its trials."""
    out = Path(tempfile.mkdtemp(dir=scratch))
    done = subprocess.run([sys.executable, "-c", EVAL, str(checkpoint), str(trials),
                           str(videos), str(out)], cwd=tree, env=_env(tree),
                          capture_output=True, text=True, check=False)
    if done.returncode:
        raise SystemExit(f"the evaluation at {tree} failed ({done.returncode}):\n"
                         f"{done.stderr[-3000:]}")
    r = json.loads((out / "results.json").read_text())
    shutil.rmtree(out)
    return {"sim_s": sum(t["time_s"] for t in r["trial_records"]), "wall_s": r["wall_s"],
            "successes": r["successes"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rev", default="d858140", help="the earlier commit")
    parser.add_argument("--checkpoint", type=Path,
                        default=ROOT / "models" / "shaft_in_hole_flow_base_ee_96",
                        help="a policy of today's recipes, rolled out by this checkout too "
                             "(default: the shipped 96 px base, cameras rendered at its size)")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    scratch = Path(tempfile.mkdtemp(prefix="craft-eval-since-"))
    then = scratch / "tree"
    try:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(then),
                        args.rev], check=True, capture_output=True)
        recipe = scratch / "recipe.toml"
        recipe.write_text(RECIPE)
        craft(then, scratch / "train-cache", "run", str(recipe))
        (checkpoint,) = (scratch / "train-cache" / "train").iterdir()
        runs = {f"{args.rev}, its policy": (then, checkpoint),
                "now, the same policy": (ROOT, checkpoint),
                f"now, {args.checkpoint.name}": (ROOT, args.checkpoint)}
        rows: dict[str, list[dict]] = {}
        for _ in range(args.repeats):
            for videos, label in ((0, "unfilmed"), (args.trials, "filmed")):
                for name, (tree, policy) in runs.items():
                    rows.setdefault(f"{name}, {label}", []).append(
                        timed_eval(tree, scratch, policy, args.trials, videos))
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(then)],
                       capture_output=True, check=False)
        shutil.rmtree(scratch, ignore_errors=True)
    table = {}
    for name, passes in rows.items():
        sim = statistics.median(r["sim_s"] for r in passes)
        wall = statistics.median(r["wall_s"] for r in passes)
        table[name] = {"sim_s": sim, "wall_s": wall, "sim_per_wall": sim / wall,
                       "successes": passes[0]["successes"]}
    for label in ("unfilmed", "filmed"):
        before = table[f"{args.rev}, its policy, {label}"]["sim_per_wall"]
        for name in runs:
            table[f"{name}, {label}"]["ratio"] = table[f"{name}, {label}"]["sim_per_wall"] / before
    if args.json:
        print(json.dumps({"rev": args.rev, "trials": args.trials, "repeats": args.repeats,
                          "rows": {k: {x: round(y, 3) for x, y in v.items()}
                                   for k, v in table.items()}}))
        return
    print(f"shaft_in_hole, {args.trials} trials (seeds 1000-), one worker, medians of "
          f"{args.repeats} pass(es); ratio: sim/wall over {args.rev}'s with its policy")
    width = max(map(len, table)) + 1
    print(f"{'':<{width}} {'sim s':>7} {'wall s':>7} {'sim/wall':>9} {'ratio':>6} {'succ':>5}")
    for name, r in table.items():
        print(f"{name:<{width}} {r['sim_s']:>7.1f} {r['wall_s']:>7.2f} {r['sim_per_wall']:>9.1f} "
              f"{r['ratio']:>6.2f} {r['successes']:>5}")


if __name__ == "__main__":
    main()
