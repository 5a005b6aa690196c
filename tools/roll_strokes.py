"""roll_plasticine's strokes: how a policy's palm moves over the log against the demonstrator's.

    python tools/roll_strokes.py EVAL_ARTIFACT [EVAL_ARTIFACT ...] --dataset DATASET.hdf5
        [--trials 20] [--demos 20]

For each trial's trace (the joints at the policy rate, ``traces/*.npz`` of a ``craft eval``
artifact) and each demonstration of the dataset, the palm's path by forward kinematics
(the env's own Pinocchio model), from 8 s (after the approach) to 3 s before the end:
- ``span``: the 5th–95th percentile of its travel along the rolling direction (the path's
  principal axis in the table's plane); the demonstrator's strokes are ±24 mm;
- ``reversals/s``: how often that travel changes direction (moving faster than 1 mm/s): the
  demonstrator's one stroke every ~2 s is 0.5 per second;
- ``rolling``: the share of that time the palm is within 6 mm of its height while rolling
  in the demos (their median), i.e. on the log rather than above it;
- ``lowest gap``: the palm-to-table gap at its lowest (the 1st percentile of that time),
  which sets how thin the log is pressed: the demonstrator closes it to ~16 mm.
Prints a row per artifact (medians over its trials) and one for the demonstrations; with
``--per-trial``, also each trial's lowest gap beside its outcome (success, l/d, peak palm force
from the artifact's results.json, matched by the trace's scene seed).
"""

from __future__ import annotations

import argparse
import glob
import os
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("evals", type=Path, nargs="+")
    parser.add_argument("--dataset", type=Path, required=True)
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--demos", type=int, default=20)
    parser.add_argument("--per-trial", action="store_true")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import h5py

    from stages.sim.env import Env
    from stages.tasks import get_task
    from stages.tasks.roll_plasticine import PALM_BOTTOM_M

    env = Env(get_task("roll_plasticine"), "nominal", 16, render=False)
    kin = env.kinematics

    def path(q: np.ndarray) -> np.ndarray:
        out = []
        for row in q:
            full = np.zeros(kin.model.nq)
            full[:7] = row[:7]
            out.append(kin.tcp(full)[0])
        return np.asarray(out)

    demos = []
    with h5py.File(args.dataset) as f:
        for name in sorted(f["data"])[:args.demos]:
            g = f["data"][name]
            demos.append((path(g["obs/robot0_joint_pos"][()]), g["timestamps"][()]))
    z_roll = float(np.median([np.median(_window(p, t)[:, 2]) for p, t in demos]))
    rows = {"demonstrations": [_strokes(p, t, z_roll) for p, t in demos]}
    trials: dict[str, list[tuple[int, tuple[float, float, float, float]]]] = {}
    for art in args.evals:
        files = sorted(glob.glob(str(art / "traces" / "*.npz")))[:args.trials]
        trials[str(art)] = [(int(Path(f).stem.split("_")[-1]),
                             _strokes(path(np.load(f)["q"]), np.load(f)["t"], z_roll))
                            for f in files]
        rows[str(art)] = [stats for _, stats in trials[str(art)]]
    print(f"{'':<60} {'span mm':>8} {'reversals/s':>12} {'rolling':>8} {'lowest gap mm':>14}")
    for name, stats in rows.items():
        span, rev, on, low = (float(np.median([s[i] for s in stats])) for i in range(4))
        print(f"{name[-60:]:<60} {span * 1e3:>8.1f} {rev:>12.2f} {on:>8.0%} "
              f"{(low - PALM_BOTTOM_M) * 1e3:>14.1f}")
    if args.per_trial:
        import json

        for art in args.evals:
            records = {r["seed"]: r for r in
                       json.loads((art / "results.json").read_text())["trial_records"]}
            print(f"{art}: seed, lowest gap mm, success, l/d, peak palm force N")
            for seed, strokes in trials[str(art)]:
                r = records.get(seed, {})
                print(f"  {seed:>6} {(strokes[3] - PALM_BOTTOM_M) * 1e3:>6.1f} "
                      f"{r.get('success', '?')!s:>6} {r.get('l_over_d', float('nan')):>5.2f} "
                      f"{r.get('peak_force_n', float('nan')):>5.1f}")


def _window(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    return p[(t > 8.0) & (t < t.max() - 3.0)]


def _strokes(p: np.ndarray, t: np.ndarray,
             z_roll: float) -> tuple[float, float, float, float]:
    sel = (t > 8.0) & (t < t.max() - 3.0)
    xy = p[sel, :2] - p[sel, :2].mean(axis=0)
    axis = np.linalg.svd(xy, full_matrices=False)[2][0]
    along = xy @ axis
    v = np.gradient(along, t[sel])
    moving = np.sign(v[np.abs(v) > 1e-3])
    reversals = float(np.sum(np.diff(moving) != 0)) / float(np.ptp(t[sel]))
    span = float(np.subtract(*np.percentile(along, [95, 5])))
    rolling = float(np.mean(np.abs(p[sel, 2] - z_roll) < 0.006))
    return span, reversals, rolling, float(np.percentile(p[sel, 2], 1))


if __name__ == "__main__":
    main()
