"""``craft collect``: teleoperated demonstrations of a task, one raw file per episode.

Episodes are independent and deterministic in their seed, so a collect that was killed resumes
from the finished files in its work directory, and worker processes give the same files as a
serial run.

With ``operator = "keyboard"`` a person drives the leader from the MuJoCo viewer
(:mod:`stages.sim.human`, :mod:`stages.sim.viewer`) through the same leader, follower, force
feedback and streams; such episodes carry ``operator = "human"``. A person's demos are not a
function of the config, so a human collect's config carries a ``session`` id (a fresh one per
``craft collect``, :func:`new_session`): its cache key is never another session's, and the same
id resumes a session that crashed from the episodes it had kept (each is written as it is kept).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from stages.common.backends import Runtime, map_jobs
from stages.common.errors import BadInput, StageFailed
from stages.common.progress import ProgressFn, no_progress
from stages.common.settings import MAX_SEED, check, check_seed, setting
from stages.common.stage import Stage
from stages.sim.clocks import (
    CAMERA_RATE_HZ,
    CAMERA_SIZE_PX,
    FOLLOWER_RATE_HZ,
    LEADER_RATE_HZ,
    POLICY_RATE_HZ,
    ticks_per_period,
)

OPERATORS = ("scripted", "keyboard", "spacemouse", "gamepad")
HUMAN_OPERATORS = ("keyboard",)  # a person at the viewer; the other devices are refused
MISSING_DEVICE = {
    "spacemouse": "a 3Dconnexion SpaceMouse driver (no HID reader is built in)",
    "gamepad": "a joystick driver (no gamepad reader is built in)",
}
PREVIEW_FILE = "preview.png"
COUNTDOWN_S = 3.0  # [s] between a person's episodes


def new_session() -> str:
    """A fresh session id for a human collect: the time it started and 4 random hex digits."""
    return time.strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(2)


@dataclass(frozen=True)
class CollectConfig:
    """What determines the demonstrations (all of it is in the cache key)."""

    task: str = setting("shaft_in_hole", "Task name (see `craft tasks`).")
    episodes: int = setting(50, "Demonstrations to record.", low=1, high=10_000)
    seed: int = setting(0, "Collection seed: episode i has the scene seed seed + i.", low=0,
                        high=MAX_SEED)
    variant: str = setting("nominal", "The scene's variant: nominal or an OOD one (--scene: the "
                           "same; train's --variant is the model's).", aliases=("--scene",))
    operator: str = setting("scripted", "Who drives the leader arm: the task's scripted "
                            "operator, or a person at the keyboard in the MuJoCo viewer.",
                            choices=OPERATORS)
    session: str = setting("", "A human collect's session id (new for each craft collect; the "
                           "same id resumes a crashed session).")
    camera_size: int = setting(CAMERA_SIZE_PX, "Rendered camera size.", low=16, high=256,
                               unit="px")
    rate_hz: float = setting(
        POLICY_RATE_HZ, "Command rate: the leader's joints are sent to the follower, and a policy "
        "trained on these demos acts, this often (the action contract, stages.sim.command).",
        above=0, high=100, unit="Hz", name="rate")
    search: str = setting(
        "", "The insertion operators' search on the face: spiral (an Archimedean spiral about "
        "the hole's estimate, steered by eye) | field (the hand led along the spiral's "
        "direction at the peg's place: a function of where the peg is) | servo (a fresh look "
        "at the offset every tick); '': the task's own (spiral).",
        choices=("", "spiral", "field", "servo"))
    perturb_rad: float = setting(
        0.0, "DART-style recovery data: Gaussian noise of this std on every joint target sent "
        "to the follower, drawn each policy tick from the episode's own stream; the operator "
        "corrects from where the arm lands, and the demo records the command the operator "
        "sent (the label), so a policy sees states off the path with the way back. 0: off.",
        low=0, high=0.05, unit="rad", name="perturb")
    perturb_tau_s: float = setting(
        0.0, "The perturbation's correlation time: an Ornstein-Uhlenbeck process of std "
        "perturb_rad, smooth for a tau of many policy ticks (a white draw per tick jerks the "
        "joint targets: in contact, force spikes). 0: white.", low=0, high=60, unit="s",
        name="perturb_tau")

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
        if self.operator in MISSING_DEVICE:
            raise BadInput(f"collect.operator = {self.operator}: needs "
                           f"{MISSING_DEVICE[self.operator]}; record with operator keyboard")
        if self.human and not self.session:
            raise BadInput(f"collect.operator = {self.operator} is a person: the config needs a "
                           "session id (craft collect makes one)")
        searches = getattr(getattr(task, "operator", None), "SEARCHES", ())
        if self.search and self.search not in searches:
            raise BadInput(f"collect.search = {self.search!r}: the {self.task} operator does "
                           f"not search a face (only the insertion tasks' do)")
        if self.human and self.perturb_rad:
            raise BadInput(f"collect.perturb_rad = {self.perturb_rad:g}: perturbations are for the "
                           "scripted operator (a person's demos are recorded as driven)")
        if not self.human and self.session:
            raise BadInput("collect.session is for a person's demos; a scripted collect is "
                           "reproducible from its config")

    @property
    def human(self) -> bool:
        return self.operator in HUMAN_OPERATORS


def run(config: CollectConfig, inputs: dict[str, Path], out_dir: Path,
        progress: ProgressFn | None = None, *, keys: Any = None,
        countdown_s: float = COUNTDOWN_S, **runtime: Any) -> Path:
    """Collect ``config.episodes`` episodes into ``out_dir/episodes``; write ``summary.json``.

    ``runtime`` (:class:`~stages.common.backends.Runtime`'s fields) says where episodes run.
    On dask the workers must see ``out_dir`` (a shared file system). A human collect runs here:
    ``keys`` (a :class:`~stages.sim.human.KeyScript`) replays keys headless; without it the
    viewer opens and a person types them (``countdown_s`` between episodes)."""
    from stages.data import raw

    where = Runtime(**runtime)
    progress = progress or no_progress
    episodes_dir = out_dir / "episodes"
    episodes_dir.mkdir(parents=True, exist_ok=True)
    seeds = [config.seed + i for i in range(config.episodes)]
    todo = [s for s in seeds if raw.read_attrs(raw.episode_path(episodes_dir, s)) is None]
    start = time.perf_counter()
    done = len(seeds) - len(todo)
    progress(done, len(seeds), f"{done} resumed" if done else "episodes")
    if config.human:
        if where.workers > 1 or where.backend != "local":
            raise BadInput("a person's collect runs in this process: workers 1, backend local")
        discarded = _collect_human(config, episodes_dir, todo, keys, countdown_s,
                                   lambda n: progress(done + n, len(seeds), "episodes"))
        records = [raw.read_attrs(raw.episode_path(episodes_dir, s)) for s in seeds]
        if not any(records):
            raise StageFailed(f"collect session {config.session}: no episode was kept, "
                              "nothing to publish")
        summary = _summary(config, records, time.perf_counter() - start, done)
        summary.update(operator="human", device=config.operator, session=config.session,
                       requested=config.episodes, discarded=discarded)
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return out_dir
    jobs = [(asdict(config), episodes_dir, s) for s in todo]
    for _ in map_jobs(_collect_one, jobs, where):
        done += 1
        progress(done, len(seeds), "episodes")
    records = [raw.read_attrs(raw.episode_path(episodes_dir, s)) for s in seeds]
    summary = _summary(config, records, time.perf_counter() - start, len(seeds) - len(todo))
    if (out_dir / PREVIEW_FILE).exists():
        summary["preview"] = PREVIEW_FILE
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return out_dir


def reuse_episodes(config: CollectConfig, work: Path,
                   done: Sequence[tuple[Path, Mapping[str, Any]]]) -> str:
    """Link into ``work`` the episodes of this collect's seeds that finished collects of the
    same config but for ``episodes`` hold (an episode is a function of its seed and the rest of
    the config, and the cache passes only artifacts of the same code): 50 -> 100 episodes
    records only the 50 new ones. A person's session is never reused."""
    from stages.data import raw

    if config.human:
        return ""
    mine = {k: v for k, v in json.loads(json.dumps(asdict(config))).items() if k != "episodes"}
    episodes = work / "episodes"
    seeds = range(config.seed, config.seed + config.episodes)
    linked, sources = 0, set()
    for artifact, theirs in done:
        if {k: v for k, v in theirs.items() if k != "episodes"} != mine:
            continue
        for seed in seeds:
            src, dst = raw.episode_path(artifact / "episodes", seed), raw.episode_path(episodes, seed)
            if src.is_file() and not dst.exists():
                episodes.mkdir(parents=True, exist_ok=True)
                try:
                    os.link(src, dst)  # read-only artifacts: one copy on disk
                except OSError:
                    shutil.copy2(src, dst)
                linked += 1
                sources.add(artifact.name[:8])
                if seed == config.seed and (artifact / PREVIEW_FILE).is_file():
                    shutil.copy2(artifact / PREVIEW_FILE, work / PREVIEW_FILE)
    if not linked:
        return ""
    return f"{linked} episode(s) of collect {', '.join(sorted(sources))}"


STAGE = Stage("collect", CollectConfig, run, reuse=reuse_episodes)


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
    from stages.sim.robot import NQ_ARM
    from stages.sim.teleop import run_episode
    from stages.tasks import get_task
    from stages.tasks.insertion_operator import InsertionOperator

    config_dict, episodes_dir, seed = job
    config = CollectConfig(**config_dict)
    task = get_task(config.task)
    env = _env(config)
    env.reset(seed, split="train")
    operator = task.make_operator(env, seed_streams.rng("train", seed, seed_streams.OPERATOR))
    if config.search:  # checked: only an insertion operator searches a face
        assert isinstance(operator, InsertionOperator)
        operator.SEARCH = config.search  # this operator's, over its class's
    perturb = None
    if config.perturb_rad:  # its own stream: the scene and the operator draw as without it
        perturb = Perturbation(seed_streams.rng("train", seed, seed_streams.PERTURB),
                               config.perturb_rad, config.perturb_tau_s, 1.0 / env.rate_hz,
                               NQ_ARM)
    streams = run_episode(env, operator, perturb=perturb)
    _write(config, env, streams, episodes_dir, seed,
           {"operator": config.operator, "search": config.search or "default",
            "perturb_rad": config.perturb_rad, "perturb_tau_s": config.perturb_tau_s})


class Perturbation:
    """DART-style noise on the joint targets, one draw per policy tick: white, or an
    Ornstein-Uhlenbeck process of correlation time ``tau_s`` (std ``sigma`` at every tick,
    the first draw included)."""

    def __init__(self, rng: Any, sigma: float, tau_s: float, dt_s: float, n: int):
        import math

        self.rng, self.sigma, self.n = rng, sigma, n
        self.a = math.exp(-dt_s / tau_s) if tau_s > 0 else 0.0
        self.x = None

    def __call__(self) -> Any:
        draw = self.rng.normal(0.0, self.sigma, self.n)
        if self.x is None or self.a == 0.0:
            self.x = draw
        else:
            self.x = self.a * self.x + (1.0 - self.a**2) ** 0.5 * draw
        return self.x


def _env(config: CollectConfig) -> Any:
    """The env of ``config``'s task world, built once per process."""
    from stages.sim.env import Env
    from stages.tasks import get_task

    key = (config.task, config.variant, config.camera_size, config.rate_hz)
    env = _ENVS.get(key)
    if env is None:
        env = _ENVS[key] = Env(get_task(config.task), config.variant, config.camera_size,
                               rate_hz=config.rate_hz)
    return env


def _write(config: CollectConfig, env: Any, streams: Any, episodes_dir: Path, seed: int,
           extra: dict[str, Any]) -> None:
    """The raw file of the episode just run in ``env`` (and the preview, for the first seed)."""
    from stages.data import raw

    task = env.task
    attrs = {
        "task": task.name, "variant": config.variant, "instruction": task.instruction,
        "seed": seed, "success": env.success(), "duration_s": env.time_s,
        "env_args": {
            "rates": {"follower": FOLLOWER_RATE_HZ, "leader": LEADER_RATE_HZ,
                      "camera": CAMERA_RATE_HZ, "command": env.rate_hz,
                      "control": 1.0 / env.dt_s},
            "cameras": list(streams.cameras), "camera_size": config.camera_size,
            "robot": "panda (example-robot-data URDF)",
        },
        "metrics": json.dumps(env.metrics()),
        "phases": json.dumps(streams.phases),
        **extra,
    }
    arrays = streams.arrays()
    raw.write_episode(raw.episode_path(episodes_dir, seed), arrays, attrs)
    if seed == config.seed:
        write_preview(episodes_dir.parent / PREVIEW_FILE, arrays)


def _collect_human(config: CollectConfig, episodes_dir: Path, todo: list[int], keys: Any,
                   countdown_s: float, kept: Any) -> int:
    """A person records the scenes of ``todo`` in order, each written the moment it is kept
    (then ``kept(n)``, n kept so far): ``right`` or the task's time limit keeps an episode,
    ``left`` records its scene again, ``escape`` (or closing the viewer) ends the session and
    drops the episode in progress. Returns the number of discarded attempts."""
    from stages.sim.human import HumanOperator, KeyQueue
    from stages.sim.teleop import run_episode

    env = _env(config)
    task = env.task
    display = None
    if keys is None:  # a person at the keyboard, in the viewer
        from stages.sim.viewer import ViewerSession

        keys = KeyQueue()
        display = ViewerSession(env, keys, task.force_cap_n, lambda: task.contact_force(env),
                                f"{task.name} ({config.variant}): {task.instruction}")
    attempt = discarded = n_kept = 0
    message = f"session {config.session}: right keeps an episode, left records it again"
    try:
        for seed in todo:
            while True:
                env.reset(seed, split="train")
                if display is not None:
                    if not display.countdown(countdown_s, message):
                        return discarded
                    env.reset(seed, split="train")  # the same scene: undo a viewer reset
                operator = HumanOperator(keys.attempt(attempt), env.follower.tcp_pos,
                                         env.follower.tcp_rot, task.finger_m)
                attempt += 1
                on_tick = None
                if display is not None:
                    display.start(operator, f"episode {seed - config.seed + 1} of "
                                            f"{config.episodes} (scene {seed}), attempt {attempt}")
                    on_tick = display.on_tick
                streams = run_episode(env, operator, on_tick=on_tick)
                if operator.outcome == "quit":
                    return discarded
                if operator.outcome == "discard":
                    discarded += 1
                    message = f"scene {seed} discarded: again"
                    continue
                _write(config, env, streams, episodes_dir, seed, {
                    "operator": "human", "device": config.operator, "session": config.session,
                    "ended": operator.outcome or "time limit", "keys": json.dumps(operator.log)})
                n_kept += 1
                kept(n_kept)
                ok = "success" if env.success() else "failure"
                message = f"scene {seed} kept ({ok}, {env.time_s:.1f} s)"
                break
    finally:
        if display is not None:
            display.close()
    return discarded


def write_preview(path: Path, arrays: dict[str, dict]) -> None:
    """A PNG of every camera (columns) at the episode's first and last frame (rows)."""
    import imageio.v2 as imageio
    import numpy as np

    cameras = [arrays[k]["rgb"] for k in sorted(arrays) if k.startswith("camera/")]
    rows = [np.concatenate([rgb[i] for rgb in cameras], axis=1) for i in (0, -1)]
    grid = np.concatenate(rows, axis=0)
    scale = max(1, 256 // grid.shape[0])  # small cameras: enlarge so a person can see them
    imageio.imwrite(path, np.repeat(np.repeat(grid, scale, axis=0), scale, axis=1))
