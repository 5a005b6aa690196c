"""Where each trial of an insertion eval ended: depth, distance off the hole's axis and the peg's
turn against the hole's, recomputed from the trial's traces (its last joint positions through
the follower's forward kinematics, in the trial's own scene).

    python tools/insertion_end_states.py EVAL_DIR [EVAL_DIR ...] [--json]

EVAL_DIR: an eval artifact of usb_insertion or shaft_in_hole (``results.json`` and
``traces/trial_<seed>.npz``). Depth, off-axis distance and turn are the task's own trial
metrics (``depth_m``, ``off_axis_m``, ``yaw_err_deg``; they match results.json's): the turn is
the peg's yaw about the hole's axis against the hole's, wrapped to the hole's symmetry (a
quarter turn for the square hole, a half turn for the slot). The usb slot admits about 2.7° (0.3 mm of clearance a side over 12.6 mm; tested in
tests/test_task_usb_insertion.py). Each trial is classed: seated (success), in the hole (the
tip inside the hole's outline, more than 1 mm below the face), on the face (within 1 mm of the
face's height) or elsewhere (e.g. beside the block, pressed down to the table).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

INSERTIONS = ("usb_insertion", "shaft_in_hole")
FACE_M = 0.001  # within this of the face: "on the face"


def end_states(artifact: Path) -> dict:
    from stages.sim.env import Env
    from stages.tasks import get_task
    from stages.tasks.insertion import Insertion

    results = json.loads((artifact / "results.json").read_text())
    if results["task"] not in INSERTIONS:
        raise SystemExit(f"{artifact}: task {results['task']!r} is not an insertion "
                         f"({', '.join(INSERTIONS)})")
    task = get_task(results["task"])
    assert isinstance(task, Insertion)
    env = Env(task, results["variant"], render=False)
    trials = []
    for record in results["trial_records"]:
        env.reset(record["seed"], split=results.get("seed_stream", "eval"))
        q = np.load(artifact / "traces" / f"trial_{record['seed']:06d}.npz")["q"][-1]
        env.follower.reset(q[:7], task.finger_m)
        metrics = task.metrics(env)
        depth = metrics["depth_m"]
        inside = task.tip_within_outline(env)
        where = ("seated" if record["success"] else "in the hole" if inside and depth > FACE_M
                 else "on the face" if abs(depth) <= FACE_M else "elsewhere")
        trials.append({"seed": record["seed"], "success": bool(record["success"]),
                       "depth_mm": 1e3 * depth, "off_axis_mm": 1e3 * metrics["off_axis_m"],
                       "turn_deg": metrics["yaw_err_deg"], "where": where})
    return {"artifact": str(artifact), "task": results["task"], "variant": results["variant"],
            "policy": results["policy"], "train_variant": results["train_variant"],
            "trials": trials}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("artifacts", nargs="+", type=Path, metavar="EVAL_DIR")
    parser.add_argument("--json", action="store_true", help="print one JSON object per artifact")
    args = parser.parse_args()
    for artifact in args.artifacts:
        out = end_states(artifact)
        if args.json:
            print(json.dumps(out))
            continue
        trials = out["trials"]
        print(f"{artifact}: {out['task']} {out['variant']}, {out['policy']}/"
              f"{out['train_variant']}, {sum(t['success'] for t in trials)}/{len(trials)} seated")
        print(f"  {'seed':>6} {'where':<12} {'depth mm':>9} {'off axis mm':>12} {'turn °':>7}")
        for t in sorted(trials, key=lambda t: t["off_axis_mm"]):
            print(f"  {t['seed']:>6} {t['where']:<12} {t['depth_mm']:>9.1f} "
                  f"{t['off_axis_mm']:>12.1f} {t['turn_deg']:>7.1f}")
        counts = {w: sum(t["where"] == w for t in trials)
                  for w in ("seated", "in the hole", "on the face", "elsewhere")}
        print("  " + ", ".join(f"{w} {n}" for w, n in counts.items())
              + f"; medians: off axis {statistics.median(t['off_axis_mm'] for t in trials):.1f}"
              f" mm, turn {statistics.median(t['turn_deg'] for t in trials):.1f}°")


if __name__ == "__main__":
    main()
