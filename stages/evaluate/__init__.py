"""``craft eval``: closed-loop rollouts of a trained policy in the simulation it was trained for.

Scenes come from the evaluation seed stream (:mod:`stages.common.seeds`), disjoint from every
demonstration's; ``split = "train"`` replays the demonstrations' own scenes instead, so
"cannot fit" and "cannot generalise" can be told apart. The policy sees what convert gave it
in training: the same cameras on the same clock at the same raw size, resized by the same
function, and the same low-dim keys; its chunks are executed by :func:`stages.sim.rollout.rollout`
under the action contract of :mod:`stages.sim.command`. Each trial runs until the task's own
success check holds or the task's time is up. Trials are independent and seeded, so worker
processes give the same outcomes as a serial run.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from stages.common.backends import Runtime, map_jobs
from stages.common.chunks import ACTION_STEPS
from stages.common.errors import BadInput
from stages.common.metrics import wilson_interval
from stages.common.progress import ProgressFn, no_progress
from stages.common.settings import MAX_SEED, check, check_seed, setting
from stages.common.stage import Stage

RESULTS_FILE = "results.json"
# eval: held-out scenes for the figures one reports; valid: held-out scenes of the same stream
# (seeds 5000...) that every choice of a setting is made on; train: the training demos' scenes
SPLITS = ("eval", "valid", "train")
STREAM = {"eval": "eval", "valid": "eval", "train": "train"}  # the stages.common.seeds stream
FIRST_SEED = {"eval": 1000, "valid": 5000, "train": 0}
VALID_SEEDS = 5000  # the validation range's first seed: eval seeds stay below it


@dataclass(frozen=True)
class EvalConfig:
    """What determines the rollouts' outcomes (all of it is in the cache key)."""

    task: str = setting("", "Task to roll out (default: the task the checkpoint was trained "
                        "on).")
    variant: str = setting("nominal", "The scene's variant: nominal | ood-object | ood-task "
                           "(--scene: the same; train's --variant is the model's).",
                           aliases=("--scene",))
    trials: int = setting(0, "Rollouts; 0: the task's count for the variant.", low=0,
                          high=10_000)
    seed: int | None = setting(
        None, "First scene seed (seeds seed + i of the split's stream); default: "
        f"{FIRST_SEED['eval']} for eval (held out from the collection seeds), "
        f"{FIRST_SEED['valid']} for valid; for train, the training demos' own seeds.",
        low=0, high=MAX_SEED)
    split: str = setting(
        "eval", "eval: held-out scenes, for the figures you report | valid: held-out scenes "
        f"from seed {FIRST_SEED['valid']} on, to choose settings on | train: the training "
        "demos' own scenes (validation demos excluded), to tell 'cannot fit' from 'cannot "
        "generalise'.", choices=SPLITS)
    action_steps: int = setting(ACTION_STEPS, "Actions of each predicted chunk executed before "
                                "predicting again (default: 8, or the whole of a shorter "
                                "chunk; more than the policy's chunk is refused).", low=1,
                                high=1000)
    videos: int = setting(2, "Trials (the first ones) recorded as mp4.", low=0)
    max_duration_s: float = setting(0.0, "A trial's time limit; 0: the task's.", low=0,
                                    unit="s")
    snapshot: int = setting(
        0, "Roll out the policy kept at this training step (the train artifact's "
        "snapshots/step_<n>/, from train's snapshots option): a point of a learning curve; 0: "
        "the final policy.", low=0)
    sample_steps: int = setting(
        0, "Euler (flow) / DDIM (diffusion) steps of each prediction; 0: the policy's own (its "
        "training's sample_steps). ACT predicts in one pass and refuses it.", low=0, high=1000)
    temporal_ensemble: float = setting(
        0.0, "0: off (execute action_steps of each chunk); else ACT's weight decay m: predict "
        "every step and execute the mean of every chunk's prediction for that step, weighted "
        "exp(-m·i) with i = 0 the oldest (stages.common.chunks.ensemble_action).", low=0)

    def __post_init__(self) -> None:
        check(self, "eval")
        if self.seed is None and self.split != "train":
            object.__setattr__(self, "seed", FIRST_SEED[self.split])
        if self.seed is not None:
            check_seed("eval.seed", self.seed, max(self.trials, 1))


def trial_seeds(config: EvalConfig, trials: int, meta: dict[str, Any]) -> list[int]:
    """The scene seeds of ``trials`` rollouts: seed, seed + 1, ... of the split's stream; for
    the train split without a seed, the training demos' own (``meta["train_seeds"]``, the
    first ``trials``), so validation demos and dropped failures are never among them."""
    if config.seed is not None:
        return [config.seed + i for i in range(trials)]
    known = meta.get("train_seeds")
    if known is None:  # a checkpoint from before the seeds were kept: the first collection seeds
        return list(range(FIRST_SEED["train"], FIRST_SEED["train"] + trials))
    if trials > len(known):
        raise BadInput(f"eval --split train: {trials} trials asked, the policy has "
                       f"{len(known)} training demos; pass --trials {len(known)} or fewer")
    return [int(s) for s in known[:trials]]


def resolve(config: EvalConfig, checkpoint: Path) -> tuple[str, int, dict[str, Any]]:
    """(task name, trial count, policy meta) for ``config`` on ``checkpoint``."""
    from stages.policy.checkpoint import load_model
    from stages.tasks import check_variant, get_task

    _, _, ckpt_config = load_model(checkpoint)
    meta = ckpt_config["meta"]
    task = get_task(config.task or meta["task"])
    check_variant(task, config.variant)
    if config.sample_steps and ckpt_config["train"]["policy"] not in SAMPLED:
        raise BadInput(f"eval.sample_steps: {checkpoint} is an {ckpt_config['train']['policy']} "
                       f"policy, which predicts in one pass; sample steps are for "
                       f"{' and '.join(SAMPLED)}")
    chunk = int(ckpt_config["train"]["chunk"])
    if config.action_steps > chunk and config.action_steps != ACTION_STEPS \
            and not config.temporal_ensemble:  # the default: 8, or the whole of a shorter chunk
        raise BadInput(f"eval.action_steps = {config.action_steps}, but {checkpoint} predicts "
                       f"chunks of {chunk} actions; give --action-steps {chunk} or fewer")
    return task.name, config.trials or task.trials[config.variant], ckpt_config


def run(config: EvalConfig, inputs: dict[str, Path], out_dir: Path,
        progress: ProgressFn | None = None, **runtime: Any) -> Path:
    """Roll out ``inputs["checkpoint"]``; write ``results.json``, traces and videos.

    ``runtime`` (:class:`~stages.common.backends.Runtime`'s fields) says where trials run; the
    outcomes are the same wherever they do."""
    where = Runtime(**runtime)
    progress = progress or no_progress
    checkpoint = policy_dir(Path(inputs["checkpoint"]), config.snapshot)
    task_name, trials, ckpt_config = resolve(config, checkpoint)
    seeds = trial_seeds(config, trials, ckpt_config["meta"])
    (out_dir / "traces").mkdir(parents=True, exist_ok=True)
    (out_dir / "videos").mkdir(exist_ok=True)
    jobs = [(asdict(config), str(checkpoint), task_name, s, i < config.videos, str(out_dir))
            for i, s in enumerate(seeds)]
    start = time.perf_counter()
    records: list[dict[str, Any]] = []
    progress(0, trials, "trials")
    alone = where.workers <= 1 and where.backend == "local"
    for record in map_jobs(_trial, jobs, where, initializer=None if alone else _one_thread):
        records.append(record)
        progress(len(records), trials, _progress_text(records))
    results = _results(config, task_name, ckpt_config, checkpoint, records,
                       time.perf_counter() - start)
    (out_dir / RESULTS_FILE).write_text(json.dumps(results, indent=2))
    summary = {k: results[k] for k in ("task", "variant", "policy", "train_variant", "trials",
                                       "successes", "success_rate", "wilson95", "wall_s")}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return out_dir


STAGE = Stage("eval", EvalConfig, run, inputs=("checkpoint",))


def policy_dir(checkpoint: Path, snapshot: int) -> Path:
    """The policy to roll out: the train artifact ``checkpoint`` itself, or its snapshot at
    training step ``snapshot`` (BadInput naming the steps it kept)."""
    if not snapshot:
        return checkpoint
    path = checkpoint / "snapshots" / f"step_{snapshot:07d}"
    if not (path / "config.json").is_file():
        kept = sorted(int(p.name[5:]) for p in (checkpoint / "snapshots").glob("step_*"))
        raise BadInput(f"eval.snapshot = {snapshot}: {checkpoint} kept no policy at that step "
                       + (f"(kept: {', '.join(map(str, kept))})" if kept else
                          "(trained without the snapshots option)"))
    return path


def _progress_text(records: list[dict]) -> str:
    """What the progress line says after each trial (the console names the stage)."""
    return f"{sum(r['success'] for r in records)} of {len(records)} trials succeeded"


def _results(config, task_name, ckpt_config, checkpoint, records, wall_s) -> dict[str, Any]:
    successes = sum(r["success"] for r in records)
    train = ckpt_config.get("train", {})
    step = config.snapshot or train.get("steps")
    return {
        "task": task_name, "variant": config.variant,
        "policy": train.get("policy", ckpt_config["meta"].get("policy", "flow")),
        "train_variant": ckpt_config["meta"]["variant"],
        "trials": len(records), "successes": successes,
        "success_rate": successes / max(len(records), 1),
        "wilson95": list(wilson_interval(successes, len(records))),
        "seeds": [r["seed"] for r in records], "seed_stream": STREAM[config.split],
        "split": config.split,
        "trial_records": records,
        "checkpoint": {**checkpoint_ref(checkpoint),
                       "train_variant": ckpt_config["meta"]["variant"],
                       "policy": train.get("policy", "flow"), "steps": train.get("steps"),
                       "seed": train.get("seed"), "step": step,
                       "epochs": epochs(step, train, ckpt_config["meta"]),
                       "train": train,  # every training setting: the report tells runs apart
                       "base_train": ckpt_config.get("base_train")},  # and its base's
        "wall_s": round(wall_s, 3),
    }


def epochs(step: int | None, train: dict[str, Any], meta: dict[str, Any]) -> float | None:
    """Passes over the training demos' samples after ``step`` steps of the run's batch size."""
    n = meta.get("train_samples")
    if not step or not n or not train.get("batch_size"):
        return None
    return round(step * int(train["batch_size"]) / int(n), 2)


def checkpoint_ref(checkpoint: Path) -> dict[str, Any]:
    """How results.json names its checkpoint: by cache key and the artifact's place in the cache
    (``train/<key[:16]>``, relative to the cache root), so a copied or moved cache still finds
    it; only a checkpoint outside any cache (no manifest.json) is named by its path. ``metrics``:
    the training log, relative to the checkpoint."""
    metrics = "metrics.jsonl" if (checkpoint / "metrics.jsonl").is_file() else None
    try:
        key = json.loads((checkpoint / "manifest.json").read_text())["key"]
    except (OSError, ValueError, KeyError, TypeError):
        return {"path": str(checkpoint.absolute()), "metrics": metrics}
    return {"key": str(key), "artifact": f"{checkpoint.parent.name}/{checkpoint.name}",
            "metrics": metrics}


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


_CACHE: dict[tuple, Any] = {}  # a worker's policy and its tracing state, by checkpoint
_ENVS: dict[tuple, Any] = {}  # a worker's env, by task, variant, camera size and policy rate
# trace the policy's hot modules on a worker's first prediction (stages.evaluate.tracing: the
# same outcomes bit for bit, cheaper); False: eager throughout (benchmarks/eval_trials.py)
TRACE = True
SAMPLED = ("flow", "diffusion")  # the heads that integrate or denoise in steps


def set_sample_steps(expert: Any, n: int) -> None:
    """The head's steps per prediction: flow's Euler steps, diffusion's DDIM steps (at most
    its training's noise levels)."""
    if hasattr(expert, "sample_steps"):  # DiffusionHead
        expert.sample_steps = min(n, expert.train_steps)
    else:  # FlowHead
        expert.steps = n


def _trial(job: tuple) -> dict[str, Any]:
    """One closed-loop rollout; returns its record (runs in a worker, too)."""
    import numpy as np

    from stages.evaluate.tracing import traced_call
    from stages.policy.checkpoint import load_policy
    from stages.sim.env import Env
    from stages.sim.rollout import rollout
    from stages.tasks import get_task

    config_dict, checkpoint, task_name, seed, video, out_dir = job
    config = EvalConfig(**config_dict)
    key = (checkpoint, config.sample_steps)
    if key not in _CACHE:
        policy = load_policy(Path(checkpoint))
        if config.sample_steps:
            set_sample_steps(policy.net.expert, config.sample_steps)
        _CACHE.clear()
        _CACHE[key] = (policy, {"traced": not TRACE})
    policy, state = _CACHE[key]
    # the env outlives a policy: the next checkpoint of a run (a learning curve) reuses it
    scene = (task_name, config.variant, int(policy.meta["camera_size"]),
             float(policy.meta["rate_hz"]))
    if scene not in _ENVS:
        for old in _ENVS.values():
            old.close()
        _ENVS.clear()
        _ENVS[scene] = Env(get_task(task_name), config.variant, scene[2], rate_hz=scene[3])
    env = _ENVS[scene]
    # with temporal ensembling every entry of a chunk is used; else only the executed ones
    steps = None if config.temporal_ensemble else config.action_steps

    def plan(k: int, obs: dict, last_command: np.ndarray) -> np.ndarray:
        def predict() -> np.ndarray:
            return policy.predict(policy.resized(obs), last_command=last_command, steps=steps)

        if state["traced"]:
            return predict()
        state["traced"] = True  # the worker's first prediction: trace its hot modules
        chunk, state["modules"] = traced_call(policy.net, predict)
        return chunk

    policy.reset(seed)
    # one torch thread wherever the trial runs: a matmul's sums split over threads round
    # differently, and a 1e-7 difference in an action grows in contact (serial = workers = Dask)
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = rollout(env, plan, seed, STREAM[config.split], action_steps=config.action_steps,
                         temporal_ensemble=config.temporal_ensemble,
                         limit_s=config.max_duration_s, video=video,
                         observe=policy.observe if policy.obs_steps > 1 else None)
    finally:
        torch.set_num_threads(threads)
    trace: dict[str, Any] = result.trace
    np.savez(Path(out_dir) / "traces" / f"trial_{seed:06d}.npz", **trace)
    if video and result.frames:
        _write_video(Path(out_dir) / "videos" / f"trial_{seed:06d}.mp4", result.frames,
                     env.rate_hz)
    return {"seed": seed, "success": result.success,
            "time_s": round(result.time_s, 3),
            "time_to_success_s": (None if result.time_to_success_s is None
                                  else round(result.time_to_success_s, 3)),
            **{k: round(float(v), 5) for k, v in env.metrics().items() if k != "time_s"}}


def _write_video(path: Path, frames: list, fps: float) -> None:
    import imageio.v2 as imageio

    writer: Any
    with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1,
                            ffmpeg_log_level="error") as writer:
        for frame in frames:
            writer.append_data(frame)
