"""``craft collect``: teleoperated demonstrations of a task, one raw file per episode.

Episodes are independent and deterministic in their seed, so a collect that was killed resumes
from the finished files in its work directory, and worker processes give the same files as a
serial run.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from stages.common.backends import Runtime, map_jobs
from stages.common.errors import BadInput
from stages.common.progress import ProgressFn, no_progress
from stages.common.settings import MAX_SEED, check, check_seed, setting
from stages.sim.clocks import (
    CAMERA_RATE_HZ,
    CAMERA_SIZE_PX,
    FOLLOWER_RATE_HZ,
    LEADER_RATE_HZ,
    POLICY_RATE_HZ,
    ticks_per_period,
)

OPERATORS = ("scripted",)
PREVIEW_FILE = "preview.png"


@dataclass(frozen=True)
class CollectConfig:
    """What determines the demonstrations (all of it is in the cache key)."""

    task: str = setting("shaft_in_hole", "Task name (see `craft tasks`).")
    episodes: int = setting(50, "Demonstrations to record.", low=1, high=10_000)
    seed: int = setting(0, "Collection seed: episode i has the scene seed seed + i.", low=0,
                        high=MAX_SEED)
    variant: str = setting("nominal", "Task variant: nominal or an OOD variant.")
    operator: str = setting("scripted", "Who drives the leader arm.", choices=OPERATORS)
    camera_size: int = setting(CAMERA_SIZE_PX, "Rendered camera size.", low=16, high=256,
                               unit="px")
    rate_hz: float = setting(
        POLICY_RATE_HZ, "Command rate: the leader's joints are sent to the follower, and a policy "
        "trained on these demos acts, this often (the action contract, stages.sim.command).",
        above=0, high=100, unit="Hz", name="rate")

    def __post_init__(self) -> None:
        check(self, "collect")
        from stages.tasks import check_variant, get_task  # the registry: mujoco

        task = get_task(self.task)
        check_variant(task, self.variant)
        check_seed("collect.seed", self.seed, self.episodes)
        try:
            ticks_per_period(self.rate_hz, task.timestep_s)
        except ValueError as e:
            raise BadInput(f"collect.rate_hz = {self.rate_hz:g}: {e}") from None


def run(config: CollectConfig, inputs: dict[str, Path], out_dir: Path,
        progress: ProgressFn | None = None, **runtime: Any) -> Path:
    """Collect ``config.episodes`` episodes into ``out_dir/episodes``; write ``summary.json``.

    ``runtime`` (:class:`~stages.common.backends.Runtime`'s fields) says where episodes run.
    On dask the workers must see ``out_dir`` (a shared file system)."""
    from stages.data import raw

    where = Runtime(**runtime)
    progress = progress or no_progress
    episodes_dir = out_dir / "episodes"
    episodes_dir.mkdir(parents=True, exist_ok=True)
    seeds = [config.seed + i for i in range(config.episodes)]
    todo = [s for s in seeds if raw.read_attrs(raw.episode_path(episodes_dir, s)) is None]
    start = time.perf_counter()
    done = len(seeds) - len(todo)
    progress(done, len(seeds), f"collect {config.task}: {done} resumed")
    jobs = [(asdict(config), episodes_dir, s) for s in todo]
    for _ in map_jobs(_collect_one, jobs, where):
        done += 1
        progress(done, len(seeds), f"collect {config.task}")
    records = [raw.read_attrs(raw.episode_path(episodes_dir, s)) for s in seeds]
    summary = _summary(config, records, time.perf_counter() - start, len(seeds) - len(todo))
    if (out_dir / PREVIEW_FILE).exists():
        summary["preview"] = PREVIEW_FILE
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return out_dir


def _summary(config: CollectConfig, records: list[dict[str, Any] | None], wall_s: float,
             resumed: int) -> dict[str, Any]:
    ok = [r for r in records if r is not None]
    successes = sum(bool(r["success"]) for r in ok)
    return {
        "task": config.task, "variant": config.variant, "operator": config.operator,
        "episodes": len(ok), "successes": successes,
        "success_rate": successes / max(len(ok), 1),
        "seeds": [int(r["seed"]) for r in ok],
        "failed_seeds": [int(r["seed"]) for r in ok if not r["success"]],
        "sim_s": round(sum(float(r["duration_s"]) for r in ok), 3),
        "wall_s": round(wall_s, 3), "resumed": resumed,
    }


_ENVS: dict[tuple, Any] = {}


def _collect_one(job: tuple[dict, Path, int]) -> None:
    """Teleoperate the episode of ``seed`` and write its raw file (runs in a worker, too)."""
    from stages.common import seeds as seed_streams
    from stages.data import raw
    from stages.sim.env import Env
    from stages.sim.teleop import run_episode
    from stages.tasks import get_task

    config_dict, episodes_dir, seed = job
    config = CollectConfig(**config_dict)
    task = get_task(config.task)
    key = (config.task, config.variant, config.camera_size, config.rate_hz)
    env = _ENVS.get(key)
    if env is None:
        env = _ENVS[key] = Env(task, config.variant, config.camera_size, rate_hz=config.rate_hz)
    env.reset(seed, split="train")
    operator = task.make_operator(env, seed_streams.rng("train", seed, seed_streams.OPERATOR))
    streams = run_episode(env, operator)
    attrs = {
        "task": task.name, "variant": config.variant, "instruction": task.instruction,
        "seed": seed, "success": env.success(), "operator": config.operator,
        "duration_s": env.time_s,
        "env_args": {
            "rates": {"follower": FOLLOWER_RATE_HZ, "leader": LEADER_RATE_HZ,
                      "camera": CAMERA_RATE_HZ, "command": env.rate_hz,
                      "control": 1.0 / env.dt_s},
            "cameras": list(streams.cameras), "camera_size": config.camera_size,
            "robot": "panda (example-robot-data URDF)",
        },
        "metrics": json.dumps(env.metrics()),
        "phases": json.dumps(streams.phases),
    }
    arrays = streams.arrays()
    raw.write_episode(raw.episode_path(episodes_dir, seed), arrays, attrs)
    if seed == config.seed:
        write_preview(episodes_dir.parent / PREVIEW_FILE, arrays)


def write_preview(path: Path, arrays: dict[str, dict]) -> None:
    """A PNG of every camera (columns) at the episode's first and last frame (rows)."""
    import imageio.v2 as imageio
    import numpy as np

    cameras = [arrays[k]["rgb"] for k in sorted(arrays) if k.startswith("camera/")]
    rows = [np.concatenate([rgb[i] for rgb in cameras], axis=1) for i in (0, -1)]
    grid = np.concatenate(rows, axis=0)
    scale = max(1, 256 // grid.shape[0])  # small cameras: enlarge so a person can see them
    imageio.imwrite(path, np.repeat(np.repeat(grid, scale, axis=0), scale, axis=1))
