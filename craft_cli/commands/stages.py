"""The stage commands of ``craft``: collect, convert, train, pretrain and eval.

Each builds its stage's config, runs it through the cache and prints the artifact path as the
last line of stdout (``--json``: the stage's summary.json plus ``"artifact"``). The functions are
registered on the Typer app in :mod:`craft_cli.app`; torch, mujoco, the stage modules and rich
are imported inside them only.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from craft_cli import plans
from craft_cli.cache.files import ContentDir, read_manifest
from craft_cli.cache.store import Cache
from craft_cli.commands.common import (
    CacheDirOpt,
    JsonOpt,
    RestartOpt,
    VerboseOpt,
    VerifyInputsOpt,
    check_task_variant,
    emit,
    flag,
    guard,
    merge_options,
    open_cache,
    options_from,
    registry_task,
    resolve_artifact,
    run_stage,
)
from craft_cli.commands.export import execution_defaults
from stages.collect import COUNTDOWN_S, HUMAN_OPERATORS, CollectConfig, new_session
from stages.common.backends import Runtime
from stages.common.errors import BadInput
from stages.common.settings import default
from stages.convert import ConvertConfig
from stages.evaluate import EvalConfig
from stages.pretrain import PretrainConfig
from stages.train import TrainConfig

# --------------------------------------------------------------------------------------------
# stage commands


@guard
@options_from(CollectConfig, "episodes", "seed", "variant", "operator", "session", "camera_size",
              "rate_hz", "search", "perturb_rad", "perturb_tau_s", into="settings")
@options_from(Runtime, into="runtime")
def collect(
    ctx: typer.Context,
    task: Annotated[str, typer.Argument(metavar="TASK", show_default=False,
                                        help="Task name (see `craft tasks`).")],
    settings: dict[str, Any], runtime: dict[str, Any],
    keys: Annotated[Path | None, typer.Option(
        show_default=False, help="--operator keyboard without the viewer: replay this JSON key "
        "log, one list of [time_s, key] per attempt (an episode's 'keys' attribute is one).")
    ] = None,
    countdown: Annotated[float, typer.Option(
        help="--operator keyboard: seconds between a person's episodes [s].")] = COUNTDOWN_S,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Record teleoperated demonstrations of TASK in simulation (leader-follower, force feedback).

    Writes one raw episode file per demonstration (joint state and torque at 500 Hz, both
    cameras at 30 Hz, the leader at 250 Hz, the commands the follower executed at --rate). A
    killed run resumes from its finished episodes.
    --operator keyboard: you drive the leader in the MuJoCo viewer (keys in docs/guide.md), the
    force shown as an arrow and a scope; each kept episode is written at once, esc ends the
    session and publishes what was kept; --session ID resumes a crashed session.
    Prints the operator's success rate, then the raw artifact's path.
    """
    opts = merge_options(ctx, cache_dir, json_, verbose)
    check_task_variant(registry_task(task), settings["variant"])
    human = settings["operator"] in HUMAN_OPERATORS
    session = settings.pop("session") or None
    extra: dict[str, Any] = {}
    if human:
        if keys is None:  # the viewer: refuse before any work where it cannot open
            from stages.sim.viewer import check_display

            check_display()
        if session is None:
            session = new_session()
            typer.echo(f"session {session}: each episode is written as you keep it; after a "
                       f"crash, the same command with --session {session} resumes", err=True)
        extra["countdown_s"] = countdown
        if keys is not None:
            from stages.sim.human import load_key_script

            extra["keys"] = load_key_script(keys)
    elif keys is not None:
        raise BadInput("--keys replays a person's keys: it needs --operator keyboard")
    if session is not None:
        settings["session"] = session
    outcome = run_stage(opts, "collect", {"task": task, **settings}, {}, f"collect {task}",
                         **Runtime(**runtime).kwargs(), **extra)
    emit(opts, outcome)


SOURCES = ("collect", "robomimic", "lerobot")  # what craft convert's SOURCE is (--from)


@guard
@options_from(ConvertConfig, "rate_hz", "image_size", "instruction", "task", "successful_only",
              "valid_fraction", "seed", into="settings")
def convert(
    ctx: typer.Context,
    raw: Annotated[str, typer.Argument(
        metavar="SOURCE", show_default=False,
        help="A collect artifact (directory or key prefix); with --from robomimic, an HDF5 file "
             "of robomimic's layout; with --from lerobot, a LeRobotDataset v3.0 directory.")],
    settings: dict[str, Any],
    from_: Annotated[str, typer.Option(
        "--from", metavar="FORMAT",
        help="What SOURCE is: collect (craft's raw episodes) | robomimic (your own recordings: "
             "/data/demo_N/{actions, obs/KEY}; the policy rate is --rate, else the file's "
             "env_args) | lerobot (a LeRobotDataset v3.0 directory, a craft export or "
             "anyone's; the rate is its fps, each episode's task its instruction; extra "
             "lerobot).")] = "collect",
    obs_map: Annotated[list[str] | None, typer.Option(
        "--map", metavar="KEY=OBSKEY", show_default=False,
        help="--from robomimic: the file's obs key of a craft obs key (repeatable), e.g. "
             "robot0_joint_torque=joint_effort; a key without one keeps its own name. --from "
             "lerobot: the feature of a craft obs key, e.g. "
             "agentview_image=observation.images.front; a key without one takes the "
             "exporter's feature (observation.state, observation.effort, ...), else a feature "
             "of its own name.")] = None,
    verify_inputs: VerifyInputsOpt = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Synchronise SOURCE's multi-rate streams to the policy rate and write dataset.hdf5.

    The actions are the commands the follower executed at each policy tick; joint signals are
    read at the ticks, images take the last frame at or before each tick and are resized; train/valid masks and normalisation statistics are added. The
    file follows the robomimic-style layout of stages/data/schema.py. With --from robomimic,
    SOURCE is a file of your own in robomimic's layout: its demos are imported as they are
    (actions 8 wide: 7 joint targets + gripper), the streams it lacks named. With --from
    lerobot, SOURCE is a LeRobotDataset v3.0 directory (`craft export lerobot` writes one),
    imported the same way. Prints the dataset artifact's path.
    """
    opts = merge_options(ctx, cache_dir, json_, verbose)
    if from_ not in SOURCES:
        raise BadInput(f"--from {from_!r}: known {', '.join(SOURCES)}")
    if from_ == "collect":
        given = [f"--{n}" for n in ("instruction", "task") if settings[n] is not None]
        if obs_map:
            given.insert(0, "--map")
        if given:
            raise BadInput(f"{', '.join(given)}: for --from robomimic or --from lerobot (an "
                           "import), not a collect artifact")
        values = {k: v for k, v in settings.items() if k not in ("instruction", "task")}
        path = resolve_artifact(open_cache(opts), raw, "collect", "RAW")
        outcome = run_stage(opts, "convert", values, {"raw": path}, "convert", verify_inputs)
        emit(opts, outcome)
        return
    from stages.data.interop import robomimic  # h5py: only when a file is imported

    file = Path(raw)
    if from_ == "lerobot":
        if not file.is_dir():
            raise BadInput(f"SOURCE {raw}: no such directory (--from lerobot imports a "
                           "LeRobotDataset v3.0 directory)")
        pairs = robomimic.parse_map(obs_map, "FEATURE", "the dataset's feature")
    else:
        if not file.is_file():
            raise BadInput(f"SOURCE {raw}: no such file (--from robomimic imports an HDF5 file)")
        pairs = robomimic.parse_map(obs_map)
    values = {**settings, "obs_map": [f"{k}={v}" for k, v in pairs.items()] or None}
    # refused before any work: a bad setting, a source craft cannot import (demo and key named)
    config = plans.make_config(plans.load_stage("convert"), values)
    if from_ == "lerobot":
        from stages.data.interop import lerobot_import  # pyarrow, av: only for a LeRobot directory

        source: Any = lerobot_import.inspect(file, pairs, config.rate_hz, config.instruction)
        inputs: dict[str, Any] = {lerobot_import.FORMAT: ContentDir(file.absolute())}
    else:
        source = robomimic.inspect(file, pairs, config.rate_hz, config.instruction)
        inputs = {robomimic.FORMAT: file.absolute()}
    outcome = run_stage(opts, "convert", values, inputs,
                        f"convert {file.absolute().name}", verify_inputs)
    if source.missing and not opts.json:
        typer.echo(f"missing_streams: {', '.join(source.missing)} (variants that need them "
                   "refuse this dataset)")
    emit(opts, outcome)


LoggerOpt = Annotated[str, typer.Option(
    help="jsonl (metrics.jsonl and reliance.jsonl, always written) | tensorboard (also "
         "TensorBoard events in the artifact's tensorboard/; the tensorboard extra). Not in "
         "the cache key.")]


@guard
@options_from(TrainConfig, into="settings")
def train(
    ctx: typer.Context,
    dataset: Annotated[str, typer.Argument(
        metavar="DATASET", show_default=False,
        help="A convert artifact (directory or key prefix), or a dataset .hdf5 file that "
             "passes the validator (its content hash keys the run).")],
    settings: dict[str, Any],
    restart: RestartOpt = False,
    device: Annotated[str, typer.Option(
        help="auto (CUDA when present, else CPU) | cpu | cuda | cuda:N. Not in the cache key.")
    ] = "auto",
    logger: LoggerOpt = "jsonl",
    base: Annotated[str | None, typer.Option(
        show_default=False, help="A pretrain artifact (craft pretrain) to fine-tune from.")] = None,
    from_scratch: Annotated[bool, flag(
        "--from-scratch", help="Start from a random initialisation (the default without "
                               "--base; refuses --base).")] = False,
    verify_inputs: VerifyInputsOpt = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Fine-tune a VLA-style policy on DATASET (the VIB curriculum of CRAFT for variant craft).

    Per-step metrics (loss, task loss, KL, lambda) and the modality-reliance diagnostic go to
    files in the artifact (their paths are printed when training starts; --logger tensorboard
    mirrors them as TensorBoard events); checkpoints load without pickle. An interrupted run of
    the same command resumes from its last checkpoint, and says so (--restart starts over).
    Every setting of the stage is an option, grouped as the training configuration is
    (stages/policy/config.py); a recipe's [train.options] sets the same fields and reaches the
    same cache key. --restart, --device and --logger are not part of the cache key. With --base the
    backbone (policy), the action space (action_mode, action_norm, chunk) and the shapes the base learned (d_model, cnn_width,
    keypoint_stride, image_feat_dim, bottleneck_dim) are the base's (another value given is
    refused). Prints the checkpoint's path.
    """
    opts = merge_options(ctx, cache_dir, json_, verbose)
    if base is not None and from_scratch:
        raise BadInput("--base and --from-scratch exclude each other")
    from stages.train import check_logger

    check_logger(logger)  # before any stage runs
    path = resolve_dataset(open_cache(opts), dataset, "DATASET")
    check_variant_streams(path, settings["variant"], dataset)
    inputs: dict[str, Any] = {"dataset": path}
    if base is not None:
        inputs["base"] = resolve_artifact(open_cache(opts), base, "pretrain", "--base")
        from stages.train import base_settings

        adopted = base_settings(inputs["base"], head=True)  # its head, action space, shapes
        clash = [f"--{k.replace('_', '-')} {settings[k]} (the base's: {v})"
                 for k, v in adopted.items()
                 if k in settings and settings[k] != v and settings[k] != default(TrainConfig, k)]
        if clash:
            raise BadInput(f"--base {base}: a fine-tune takes its base's {', '.join(clash)}; "
                           "leave them out or pretrain a base with them")
        settings = {**settings, **adopted}
        if not opts.json:
            typer.echo("from the base: " + ", ".join(f"{k}={v}" for k, v in adopted.items()),
                       err=True)
    if settings["encoder"] == "frozen":
        if base is None:
            raise BadInput("--encoder frozen fine-tunes a pretrained encoder: give --base")
        inputs["features"] = run_stage(opts, "features", {}, {"dataset": path,
                                                               "base": inputs["base"]},
                                        "features", verify_inputs).path
    runtime: dict[str, Any] = {}
    if device != "auto":  # the stage's own default
        runtime["device"] = device
    if logger != "jsonl":
        runtime["logger"] = logger
    outcome = run_stage(opts, "train", settings, inputs,
                         f"train {settings['policy']}/{settings['variant']}", verify_inputs,
                         restart, **runtime)
    emit(opts, outcome)


@guard
@options_from(PretrainConfig, into="settings")
def pretrain(
    ctx: typer.Context,
    datasets: Annotated[list[str], typer.Argument(metavar="DATASET...", show_default=False,
                                                  help="Convert artifacts (or dataset .hdf5 files), one per task.")],
    settings: dict[str, Any],
    restart: RestartOpt = False,
    device: Annotated[str, typer.Option(help="auto | cpu | cuda | cuda:N.")] = "auto",
    logger: LoggerOpt = "jsonl",
    verify_inputs: VerifyInputsOpt = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Pretrain the base model on every DATASET with vision, language and joint positions only
    (no force, no VIB), as the VLAs the paper fine-tunes. `craft train --base` starts from it.
    Prints the checkpoint's path."""
    opts = merge_options(ctx, cache_dir, json_, verbose)
    cache = open_cache(opts)
    paths = [resolve_dataset(cache, d, "DATASET") for d in datasets]
    from stages.train import check_logger

    check_logger(logger)  # before any stage runs
    runtime: dict[str, Any] = {}
    if device != "auto":
        runtime["device"] = device
    if logger != "jsonl":
        runtime["logger"] = logger
    outcome = run_stage(opts, "pretrain", settings, {"datasets": paths},
                         f"pretrain {settings['policy']}", verify_inputs, restart, **runtime)
    emit(opts, outcome)


@guard
@options_from(EvalConfig, "task", "variant", "trials", "seed", "split", "action_steps",
              "sample_steps", "temporal_ensemble", "videos", "max_duration_s", "snapshot",
              into="settings")
@options_from(Runtime, into="runtime")
def evaluate(
    ctx: typer.Context,
    ckpt: Annotated[str, typer.Argument(metavar="CKPT", show_default=False,
                                        help="A train artifact (directory or key prefix).")],
    settings: dict[str, Any], runtime: dict[str, Any],
    verify_inputs: VerifyInputsOpt = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Roll out CKPT closed-loop in simulation; success from the task's own check.

    Writes a record per trial and results.json with the success rate and its Wilson 95%
    interval. Prints the success rate, then the results artifact's path.
    """

    opts = merge_options(ctx, cache_dir, json_, verbose)
    cache = open_cache(opts)
    path = resolve_artifact(cache, ckpt, "train", "CKPT")
    settings = {**settings, **execution_defaults(ctx, path)}
    task = settings["task"] or _trained_task(cache, path)
    spec = registry_task(task)
    variant = settings["variant"]
    check_task_variant(spec, variant)
    settings = {**settings, "task": task,
                "trials": settings["trials"] or plans.default_trials({task: spec}, task, variant)}
    outcome = run_stage(opts, "eval", settings, {"checkpoint": path},
                         f"eval {task} @ {variant}", verify_inputs, **Runtime(**runtime).kwargs())
    emit(opts, outcome)


def resolve_dataset(cache: Cache, ref: str, what: str) -> Path:
    """A dataset argument: a plain ``.hdf5`` file (not in an artifact), validated here (the
    validator's one line otherwise), or a convert artifact (:func:`resolve_artifact`)."""
    file = Path(ref)
    if file.is_file() and read_manifest(file.parent) is None:
        from stages.data.validate import validate_dataset  # h5py: only for a plain file

        validate_dataset(file)
        return file.absolute()
    if file.suffix in (".hdf5", ".h5") and not file.exists() and not (cache.root / ref).exists():
        raise BadInput(f"{what} {ref}: no such file")
    return resolve_artifact(cache, ref, "convert", what)


def check_variant_streams(path: Path, variant: str, ref: str) -> None:
    """BadInput before any work when the dataset lacks a stream ``variant`` needs (an imported
    one: its missing streams); a dataset file that is not there is left to the cache's input
    check, which names it."""
    from stages.data.schema import dataset_file, missing_streams
    from stages.policy.variants import check_streams, get_variant

    file = dataset_file(path)
    if file.is_file():
        check_streams(get_variant(variant), missing_streams(file), ref)


_UPSTREAM = ("checkpoint", "dataset", "raw")  # the inputs that lead to the demos' task


def _trained_task(cache: Cache, artifact: Path) -> str:
    """The task a checkpoint was trained on: its dataset's own record (the policy's
    ``meta.task``, from the dataset's env_args: an imported dataset names it too), else the
    collect task upstream, found by walking the manifests' inputs (through the dataset, never
    a fine-tune's base or its feature cache)."""
    try:
        recorded = json.loads((artifact / "config.json").read_text())["meta"]["task"]
    except (OSError, ValueError, KeyError, TypeError):
        recorded = None
    if isinstance(recorded, str) and recorded:
        return recorded
    path: Path | None = artifact
    for _ in range(8):
        manifest = read_manifest(path) if path is not None else None
        if manifest is None:
            break
        task = (manifest.get("config") or {}).get("task")
        if isinstance(task, str):
            return task
        inputs = manifest.get("inputs") or {}
        refs = [inputs[name] for name in _UPSTREAM if isinstance(inputs.get(name), dict)]
        if not refs:
            break
        ref = Path(refs[0]["path"])
        path = ref if ref.is_absolute() else cache.root / ref
    raise BadInput(f"cannot tell which task {artifact} was trained on; pass --task")

