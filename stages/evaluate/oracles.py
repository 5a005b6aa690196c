"""Oracles: planners that cannot be wrong about what to do, run through the real executor.

A learned policy's failure can come from the labels, the executor or the simulation rather than
from learning. Each oracle here replaces the policy by something that knows the answer and runs
through :func:`stages.sim.rollout.rollout`, the loop ``craft eval`` uses, on the scene of the
demonstration it imitates (the collection seed stream):

- ``replay``: the demo's labels in the action mode, one chunk from the reset, open loop to the
  demo's end; its executed joint torque against the recorded ``robot0_joint_torque`` shows
  whether execution reproduces teleoperation (:func:`torque_rms`);
- ``chunk``: at every re-plan the demo's own chunk for that tick, cut exactly as training cuts
  it (:func:`stages.policy.dataset.chunk_actions`), re-anchored as a policy's chunk is, with the
  eval's re-plan interval (``chunk``) and with ACT's temporal ensembling (``chunk_ensemble``);
- ``state``: the chunk of the demo sample nearest in joint space to the current state (the
  measured joints and the last command), a perfect Markov imitator: it shows whether the
  executor corrects itself once off the demo's timing.

``python benchmarks/oracles.py`` runs them on fresh demos of every task; the tests run them on
a few seeds.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from stages.data import schema
from stages.policy.dataset import (
    Demos,
    chunk_actions,
    previous_commands,
    to_absolute,
    with_tool_poses,
)
from stages.sim.rollout import Rollout, rollout

ORACLES = ("replay", "chunk", "chunk_ensemble", "state")
HORIZON = 16  # the policies' chunk (TrainConfig.chunk)
ACTION_STEPS = 8  # the eval's re-plan interval (EvalConfig.action_steps)
ENSEMBLE_M = 0.01  # ACT's temporal-ensemble weight
STATE_COMMAND_WEIGHT = 1.0  # weight of the last command beside the measured joints (state oracle)


@dataclass(frozen=True)
class Demo:
    """One demonstration of a dataset, as the oracles need it."""

    name: str
    seed: int
    actions: np.ndarray  # (T, 8) a_0 .. a_{T-1}
    joint_pos: np.ndarray  # (T, 7) q at t_k
    torque: np.ndarray  # (T, 7) robot0_joint_torque at t_k
    success: bool

    def as_demos(self) -> Demos:
        """This demo alone in the layout the training chunker takes."""
        n = len(self.actions)
        return Demos(images={}, proprio=self.torque, actions=self.actions,
                     demo_end=np.full(n, n, np.int64), instruction=np.zeros(n, np.int64),
                     instructions=("",), joint_pos=self.joint_pos,
                     anchor=previous_commands(self.actions, self.joint_pos))


def read_demos(dataset: Path, limit: int = 0) -> tuple[dict, list[Demo]]:
    """(env_args, the demos of ``dataset`` in index order; the first ``limit`` if > 0)."""
    from stages.data.validate import validate_dataset

    info = validate_dataset(Path(dataset))
    names = info.demos[:limit] if limit > 0 else info.demos
    demos = []
    with h5py.File(info.path, "r") as f:
        for name in names:
            g = f[f"{schema.DATA}/{name}"]
            demos.append(Demo(name=name, seed=int(g.attrs["seed"]),
                              actions=g[schema.ACTIONS][()].astype(np.float32),
                              joint_pos=g[f"{schema.OBS}/robot0_joint_pos"][()],
                              torque=g[f"{schema.OBS}/robot0_joint_torque"][()],
                              success=bool(g.attrs["success"])))
    return info.env_args, demos


def demo_chunk(demos: Demos, k: int, horizon: int, mode: str) -> np.ndarray:
    """The label chunk (H, A) of tick ``k`` in ``mode``, as training cuts it; past the demo's
    end (absolute and relative modes) the demonstrator holds its last command (relative: zero
    joint deltas); the measured and ee modes' labels need an observation there
    (:func:`demo_commands`)."""
    n = len(demos)
    if k < n:
        chunk, _ = chunk_actions(demos, np.array([k]), horizon, mode)
        return chunk[0]
    if mode not in ("absolute", "relative"):
        raise ValueError(f"a {mode} label past the demo's end needs an observation")
    held = np.repeat(demos.actions[-1:], horizon, axis=0).copy()
    if mode == "relative":
        held[:, : demos.anchor.shape[1]] = 0.0
    return held


def demo_commands(demos: Demos, k: int, horizon: int, mode: str, obs: dict,
                  last_command: np.ndarray) -> np.ndarray:
    """The absolute commands (H, 8) an oracle sends at tick ``k``: the demo's label chunk in
    ``mode`` turned into commands as a policy's is (from the current observation and the last
    command); past the demo's end, its last command held."""
    if k >= len(demos):
        return np.repeat(demos.actions[-1:], horizon, axis=0).astype(np.float32)
    return to_absolute(demo_chunk(demos, k, horizon, mode), mode, last_command,
                       obs["robot0_joint_pos"])


class NearestState:
    """The chunk of the demo sample nearest to (measured joints, last command) [rad]."""

    def __init__(self, demos: Demos, horizon: int, mode: str):
        self.demos, self.horizon, self.mode = demos, horizon, mode
        self.features = np.hstack([demos.joint_pos, STATE_COMMAND_WEIGHT * demos.anchor])

    def __call__(self, k: int, obs: dict, last_command: np.ndarray) -> np.ndarray:
        nq = self.demos.joint_pos.shape[1]
        x = np.r_[obs["robot0_joint_pos"], STATE_COMMAND_WEIGHT * last_command[:nq]]
        j = int(np.argmin(((self.features - x) ** 2).sum(axis=1)))
        return demo_commands(self.demos, j, self.horizon, self.mode, obs, last_command)


def run_oracle(env, demo: Demo, oracle: str, mode: str, *, horizon: int = HORIZON,
               action_steps: int = ACTION_STEPS) -> Rollout:
    """One rollout of ``oracle`` on ``demo``'s scene (train split, the demo's seed)."""
    demos = demo.as_demos()
    if mode == "ee":
        demos = with_tool_poses(demos)
    n = len(demos)
    if oracle == "replay":
        whole = demo_chunk(demos, 0, n, mode)

        def plan(k, obs, last):
            return to_absolute(whole, mode, last, obs["robot0_joint_pos"])

        return rollout(env, plan, demo.seed, "train", action_steps=n, stop_on_success=False,
                       limit_s=n / env.rate_hz)
    if oracle in ("chunk", "chunk_ensemble"):
        def plan(k, obs, last):
            return demo_commands(demos, k, horizon, mode, obs, last)

        return rollout(env, plan, demo.seed, "train", action_steps=action_steps,
                       temporal_ensemble=ENSEMBLE_M if oracle == "chunk_ensemble" else 0.0)
    if oracle == "state":
        return rollout(env, NearestState(demos, horizon, mode), demo.seed, "train",
                       action_steps=action_steps)
    raise ValueError(f"unknown oracle {oracle!r}: known {', '.join(ORACLES)}")


def torque_rms(result: Rollout, demo: Demo) -> tuple[np.ndarray, int]:
    """Per-joint rms [N·m] (7,) of executed minus recorded joint torque over the ticks both
    have (tick k ≥ 1: the trace's entry k-1), and how many ticks that is."""
    n = min(len(result.trace["tau"]), len(demo.torque) - 1)
    diff = result.trace["tau"][:n].astype(np.float64) - demo.torque[1 : n + 1]
    return np.sqrt((diff**2).mean(axis=0)), n


def evaluate(env, demos: list[Demo], modes: tuple[str, ...], oracles: tuple[str, ...] = ORACLES
             ) -> dict:
    """Every oracle in every mode on every demo: ``{mode: {oracle: rate, ..., "torque_rms_nm":
    [7] (replay, pooled over the demos' ticks), "failed": {oracle: [seeds]}}}``."""
    out: dict = {}
    for mode in modes:
        rec: dict = {"failed": {}}
        sq, ticks = np.zeros(7), 0
        for oracle in oracles:
            ok = []
            for demo in demos:
                result = run_oracle(env, demo, oracle, mode)
                ok.append(result.success)
                if oracle == "replay":
                    rms, n = torque_rms(result, demo)
                    sq, ticks = sq + rms**2 * n, ticks + n
            rec[oracle] = float(np.mean(ok)) if ok else float("nan")
            rec["failed"][oracle] = [d.seed for d, s in zip(demos, ok, strict=True) if not s]
        if "replay" in oracles:
            rec["torque_rms_nm"] = [round(float(x), 6) for x in np.sqrt(sq / max(ticks, 1))]
        out[mode] = rec
    return out
