"""The cost of an evaluation trial: simulated seconds per wall second of ``craft eval``'s trials
(``stages.evaluate._trial``, the function its workers run) against the bare env in the same
run, with where each trial's time goes.

    python benchmarks/eval_trials.py [--checkpoint models/shaft_in_hole_flow_base_ee_96]
        [--task shaft_in_hole] [--trials 4] [--seed 5000] [--repeats 1] [--json]

Rows, each over the same scenes (seeds ``--seed`` … of the validation range):
  physics             the env alone without cameras: the follower at 1 kHz holding its start
                      command (Pinocchio's impedance law, MuJoCo's step, the task's checks)
  env                 the same with both cameras rendered once a policy period (what a
                      trial that looks at every frame pays before any policy)
  eval, before        craft eval's trial as it ran before it was made cheaper: a frame
                      rendered every policy period, the IK of an end-effector chunk
                      solved for all of its H poses, the policy eager (the same outcomes,
                      bit for bit)
  eval, eager         frames rendered only where a chunk is predicted (every
                      ``action_steps`` periods), the IK solved for the executed poses only
  eval                craft eval's trial as it runs: that, with the policy's hot modules
                      traced (``stages.evaluate.tracing``)
  eval, filmed        a trial asked for on video (``--videos``): every frame, and the mp4
The eval rows split their wall time into the policy (``predict``: resize, encode, sample,
the end-effector targets' IK), rendering and the rest (the 1 kHz loop, traces). ``ratio``:
each row's simulated seconds per wall second over ``eval, before``'s. One torch thread,
as every trial runs. ``--json`` prints one object: ``{"rows": {name: {"sim_s", "wall_s",
"sim_per_wall", "ratio", "policy_s", "render_s"}}, ...}``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from unittest import mock

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path,
                        default=ROOT / "models" / "shaft_in_hole_flow_base_ee_96",
                        help="a policy (a train or pretrain artifact; default: a shipped base)")
    parser.add_argument("--task", default="", help="default: the policy's")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--seed", type=int, default=5000, help="first scene (validation range)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="passes over the rows, interleaved; the figures are the medians")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import numpy as np
    import torch

    from stages import evaluate
    from stages.evaluate import EvalConfig, _trial, resolve

    torch.set_num_threads(1)
    config = EvalConfig(trials=args.trials, seed=args.seed, split="valid", videos=0)
    task, _, ckpt = resolve(config if not args.task else
                            EvalConfig(**{**asdict(config), "task": args.task}), args.checkpoint)
    seeds = [args.seed + i for i in range(args.trials)]
    rows: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "traces").mkdir()
        (Path(tmp) / "videos").mkdir()
        for _ in range(args.repeats):
            for name in ("physics", "env"):
                rows.setdefault(name, []).append(
                    _bare(task, ckpt["meta"], seeds, render=name == "env"))
            for name, before, trace, film in (("eval, before", True, False, False),
                                              ("eval, eager", False, False, False),
                                              ("eval", False, True, False),
                                              ("eval, filmed", False, True, True)):
                evaluate.TRACE = trace
                evaluate._CACHE.clear()  # a fresh policy, traced or not on its first prediction
                _trial((asdict(config), str(args.checkpoint), task, seeds[0], False, tmp))  # warm
                with _timed() as t, _as_before(before):
                    start = time.perf_counter()
                    sim = sum(_trial((asdict(config), str(args.checkpoint), task, s, film,
                                      tmp))["time_s"] for s in seeds)
                    wall = time.perf_counter() - start
                rows.setdefault(name, []).append({"sim_s": sim, "wall_s": wall, **t})
    table = {name: {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
             for name, runs in rows.items()}
    base = table["eval, before"]["sim_s"] / table["eval, before"]["wall_s"]
    for row in table.values():
        row["sim_per_wall"] = row["sim_s"] / row["wall_s"]
        row["ratio"] = row["sim_per_wall"] / base
    if args.json:
        print(json.dumps({"checkpoint": str(args.checkpoint), "task": task,
                          "policy": ckpt["train"]["policy"], "trials": args.trials,
                          "seeds": seeds, "repeats": args.repeats,
                          "rows": {k: {x: round(y, 3) for x, y in v.items()}
                                   for k, v in table.items()}}))
        return
    print(f"{task}, {ckpt['train']['policy']} policy {args.checkpoint.name}, {args.trials} "
          f"trials (seeds {seeds[0]}–{seeds[-1]}), one torch thread, {args.repeats} pass(es)")
    print(f"{'':<18} {'sim s':>7} {'wall s':>7} {'sim/wall':>9} {'ratio':>6} {'policy s':>9} "
          f"{'render s':>9}")
    for name, r in table.items():
        print(f"{name:<18} {r['sim_s']:>7.1f} {r['wall_s']:>7.2f} {r['sim_per_wall']:>9.1f} "
              f"{r['ratio']:>6.2f} {r.get('policy_s', float('nan')):>9.2f} "
              f"{r.get('render_s', float('nan')):>9.2f}")


def _bare(task_name: str, meta: dict, seeds: list[int], render: bool) -> dict:
    """The env alone over ``seeds``: the start command held for the task's time limit."""
    from stages.sim.env import Env
    from stages.sim.rollout import time_up
    from stages.tasks import get_task

    env = Env(get_task(task_name), "nominal", int(meta["camera_size"]), render=render,
              rate_hz=float(meta["rate_hz"]))
    sim = wall = 0.0
    for seed in seeds:
        start = time.perf_counter()
        env.reset(seed, split="eval")
        hold = env.command.copy()
        while not time_up(env, env.task.max_duration_s):
            env.step(hold)
            env.success()
        wall += time.perf_counter() - start
        sim += env.time_s
    env.close()
    return {"sim_s": sim, "wall_s": wall}


@contextlib.contextmanager
def _as_before(on: bool):
    """With ``on``, the executor as it was: every ``Env.step`` renders its period's frame
    (``look`` forced True) and every prediction solves its whole chunk (``steps`` None)."""
    from stages.policy.checkpoint import Policy
    from stages.sim.env import Env

    if not on:
        yield
        return
    step, predict = Env.step, Policy.predict
    with mock.patch.object(Env, "step", lambda self, action, look=True: step(self, action, True)), \
            mock.patch.object(Policy, "predict",
                              lambda self, obs, instruction=None, last_command=None, steps=None:
                              predict(self, obs, instruction, last_command, None)):
        yield


@contextlib.contextmanager
def _timed():
    """Time spent in the policy's ``predict`` and in ``Env.render_frame`` meanwhile [s]."""
    from stages.policy.checkpoint import Policy
    from stages.sim.env import Env

    spent = {"policy_s": 0.0, "render_s": 0.0}
    saved = {}

    def wrap(cls, name, key):
        fn = getattr(cls, name)
        saved[(cls, name)] = fn

        def timed(*a, **k):
            start = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[key] += time.perf_counter() - start
        setattr(cls, name, timed)

    wrap(Policy, "predict", "policy_s")
    wrap(Env, "render_frame", "render_s")
    try:
        yield spent
    finally:
        for (cls, name), fn in saved.items():
            setattr(cls, name, fn)


if __name__ == "__main__":
    main()
