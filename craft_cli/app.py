"""The ``craft`` command line (DESIGN.md, "CLI contract").

Each stage command builds its stage's config, runs it through the cache and prints the artifact
path as the last line of stdout (``--json``: the stage's summary.json plus ``"artifact"``).
Exit codes: 0 ok, 1 stage failure, 2 bad input. Everything heavy (torch, mujoco, the stage
modules, rich) is imported inside the command functions, so ``craft --help`` stays fast.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, TypeVar

import typer

from stages.errors import BadInput, CraftError

if TYPE_CHECKING:
    from craft_cli.cache import Cache, Outcome

DEFAULT_CACHE_DIR = ".craft"

app = typer.Typer(
    name="craft",
    help="CRAFT in simulation: collect teleop demos, convert, train force-aware VLA policies, "
         "evaluate and report, every stage cached by content.\n\n"
         "Quick start: craft run recipes/quickstart.toml",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
    context_settings={"help_option_names": ["-h", "--help"]},
)
cache_app = typer.Typer(help="Inspect and maintain the stage cache (ls, verify, gc).",
                        no_args_is_help=True, rich_markup_mode="markdown")
app.add_typer(cache_app, name="cache")


# --------------------------------------------------------------------------------------------
# common options


CacheDirOpt = Annotated[Path | None, typer.Option(
    "--cache-dir", envvar="CRAFT_CACHE_DIR", show_default=False,
    help="Stage cache directory (default: .craft/ in the working dir).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one machine-readable JSON object.")]
VerboseOpt = Annotated[bool, typer.Option("-v", "--verbose", help="More output; tracebacks on errors.")]


@dataclass
class Options:
    cache_dir: Path | None = None
    json: bool = False
    verbose: bool = False

    @property
    def cache_root(self) -> Path:
        return self.cache_dir if self.cache_dir is not None else Path(DEFAULT_CACHE_DIR)


def _options(ctx: typer.Context, cache_dir: Path | None, json_: bool, verbose: bool) -> Options:
    """Merge a command's common options with those given before the command (``craft -v run``)."""
    root = ctx.find_root()
    base = root.obj if isinstance(root.obj, Options) else Options()
    merged = Options(cache_dir if cache_dir is not None else base.cache_dir,
                     json_ or base.json, verbose or base.verbose)
    root.obj = merged
    if merged.verbose:
        import logging

        logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                            format="%(levelname)s %(name)s: %(message)s")
    return merged


def _version(value: bool) -> None:
    if value:
        from craft_cli import __version__

        typer.echo(f"craft {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    ctx: typer.Context,
    cache_dir: CacheDirOpt = None,
    json_: JsonOpt = False,
    verbose: VerboseOpt = False,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    ctx.obj = Options(cache_dir, json_, verbose)


F = TypeVar("F", bound=Callable[..., Any])


def _guard(fn: F) -> F:
    """Turn a CraftError into one ``error: ...`` line on stderr and its exit code."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from craft_cli.console import error_line

        ctx = kwargs.get("ctx")
        try:
            return fn(*args, **kwargs)
        except CraftError as exc:
            if _verbose(ctx, kwargs):
                import traceback

                traceback.print_exc(file=sys.stderr)
            error_line(str(exc))
            raise typer.Exit(exc.exit_code) from None
        except KeyboardInterrupt:
            error_line("interrupted (partial work stays in the cache's .work/ and resumes)")
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort):
            raise
        except Exception as exc:
            if type(exc).__module__.startswith(("click", "typer")):
                raise
            if _verbose(ctx, kwargs):
                import traceback

                traceback.print_exc(file=sys.stderr)
                error_line(f"internal error: {type(exc).__name__}: {exc}")
            else:
                error_line(f"internal error: {type(exc).__name__}: {exc} (run with -v for the traceback)")
            raise typer.Exit(1) from None

    return wrapper  # type: ignore[return-value]


def _verbose(ctx: Any, kwargs: dict[str, Any]) -> bool:
    if kwargs.get("verbose"):
        return True
    root = ctx.find_root() if ctx is not None else None
    return bool(root is not None and isinstance(root.obj, Options) and root.obj.verbose)


# --------------------------------------------------------------------------------------------
# helpers shared by the stage commands


def _cache(opts: Options) -> Cache:
    from craft_cli.cache import Cache

    return Cache(opts.cache_root)


def _artifact(cache: Cache, ref: str, stage: str, what: str) -> Path:
    """Resolve a positional artifact argument: a directory (or a file in one), a path relative
    to the cache, or a key prefix of a ``stage`` artifact. BadInput unless it is a ``stage``
    artifact."""
    from craft_cli.cache import read_manifest

    candidates = [Path(ref), cache.root / ref]
    path = next((p for p in candidates if p.is_dir()), None)
    if path is None and Path(ref).is_file() and read_manifest(Path(ref).parent) is not None:
        path = Path(ref).parent
    if path is None:
        path = cache.find(ref, stage)
    if path is None:
        raise BadInput(f"{what} {ref}: no such artifact directory (expected a {stage} artifact "
                       f"in {cache.root}/{stage}/)")
    manifest = read_manifest(path)
    if manifest is None:
        raise BadInput(f"{what} {ref}: not a craft artifact (no manifest.json)")
    if manifest.get("stage") != stage:
        raise BadInput(f"{what} {ref}: is a {manifest.get('stage')} artifact; expected {stage}")
    return path.absolute()


def _run_stage(opts: Options, stage: str, values: dict[str, Any], inputs: dict[str, Any],
               label: str, **runtime: Any) -> Outcome:
    """Build the config of ``stage`` from ``values`` and run it through the cache."""
    from craft_cli.console import StageConsole
    from craft_cli.pipeline import load_stage, make_config

    impl = load_stage(stage)
    config = make_config(impl, values)
    cache = _cache(opts)
    with StageConsole() as ui:
        cache.log = ui.note
        outcome = cache.run(stage, impl.run, config, inputs, progress=ui.progress(label),
                            schema_version=impl.schema_version, **runtime)
        ui.finished(label, outcome)
    return outcome


def _emit(opts: Options, outcome: Outcome, extra: dict[str, Any] | None = None) -> None:
    """The stage command's stdout: summary (or JSON), then the artifact path as the last line."""
    summary = outcome.summary
    if opts.json:
        typer.echo(json.dumps({**summary, **(extra or {}), "artifact": str(outcome.path)},
                              default=str))
        return
    for key, value in summary.items():
        if isinstance(value, (str, int, float, bool)) or value is None:
            text = f"{value:.4g}" if isinstance(value, float) else str(value)
            if isinstance(value, str) and value and (outcome.path / value).is_file():
                text = str(outcome.path / value)  # summaries name files relative to the artifact
            typer.echo(f"{key}: {text}")
    typer.echo(str(outcome.path))


def _task(name: str) -> Any:
    """The registry's task ``name`` (UnknownName lists those that exist)."""
    from craft_cli.pipeline import load_tasks
    from stages.errors import UnknownName

    registry = load_tasks()
    if registry is None:
        raise CraftError("the task registry (stages.tasks.TASKS) is not available")
    if name not in registry:
        raise UnknownName("task", name, registry)
    return registry[name]


def _check_variant(task: Any, variant: str) -> None:
    known = tuple(getattr(task, "variants", ()) or ())
    if known and variant not in known:
        raise BadInput(f"unknown variant {variant!r} of task {getattr(task, 'name', '?')}; "
                       f"known: {', '.join(known)}")


BackendOpt = Annotated[str, typer.Option(
    help="Where jobs run: local (worker processes) or dask (a Dask cluster; optional extra).")]
SchedulerOpt = Annotated[str | None, typer.Option(
    show_default=False, help="Dask scheduler address (e.g. tcp://host:8786); with --backend "
    "dask and none given, a local cluster of --workers processes on 127.0.0.1.")]


def _backend_runtime(backend: str, scheduler: str | None) -> dict[str, Any]:
    """Runtime keyword arguments for the backend (none for the default: local processes)."""
    from stages.backends import check_backend

    check_backend(backend, scheduler)
    out: dict[str, Any] = {}
    if backend != "local":
        out["backend"] = backend
    if scheduler:
        out["scheduler"] = scheduler
    return out


# --------------------------------------------------------------------------------------------
# stage commands


@app.command()
@_guard
def collect(
    ctx: typer.Context,
    task: Annotated[str, typer.Argument(metavar="TASK", show_default=False,
                                        help="Task name (see `craft tasks`).")],
    episodes: Annotated[int, typer.Option(min=1, help="Demonstrations to record.")] = 50,
    seed: Annotated[int, typer.Option(min=0, help="Collection seed (episode seeds derive from it).")] = 0,
    variant: Annotated[str, typer.Option(help="Task variant: nominal or an OOD variant.")] = "nominal",
    operator: Annotated[str, typer.Option(help="Who drives the leader arm.")] = "scripted",
    camera_size: Annotated[int, typer.Option(min=8, help="Rendered camera size [px].")] = 128,
    workers: Annotated[int, typer.Option(min=1, help="Parallel episode processes (not in the key).")] = 1,
    backend: BackendOpt = "local", scheduler: SchedulerOpt = None,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Record teleoperated demonstrations of TASK in simulation (leader-follower, force feedback).

    Writes one raw episode file per demonstration (joint state and torque at 500 Hz, both
    cameras at 30 Hz, leader commands). A killed run resumes from its finished episodes.
    Prints the operator's success rate, then the raw artifact's path.
    """
    opts = _options(ctx, cache_dir, json_, verbose)
    spec = _task(task)
    _check_variant(spec, variant)
    outcome = _run_stage(opts, "collect", {
        "task": task, "episodes": episodes, "seed": seed, "variant": variant,
        "operator": operator, "camera_size": camera_size}, {}, f"collect {task}", workers=workers,
        **_backend_runtime(backend, scheduler))
    _emit(opts, outcome)


@app.command()
@_guard
def convert(
    ctx: typer.Context,
    raw: Annotated[str, typer.Argument(metavar="RAW", show_default=False,
                                       help="A collect artifact (directory or key prefix).")],
    rate: Annotated[float, typer.Option(min=0.1, help="Policy rate to resample to [Hz].")] = 20.0,
    image_size: Annotated[int, typer.Option(min=8, help="Image size in the dataset [px].")] = 96,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Synchronise RAW's multi-rate streams to the policy rate and write dataset.hdf5.

    Joint signals are interpolated at the policy ticks, images take the last frame before each
    tick; images are resized; train/valid masks and normalisation statistics are added. The
    file follows the robomimic-style layout of DESIGN.md. Prints the dataset artifact's path.
    """
    opts = _options(ctx, cache_dir, json_, verbose)
    path = _artifact(_cache(opts), raw, "collect", "RAW")
    outcome = _run_stage(opts, "convert", {"rate_hz": rate, "image_size": image_size},
                         {"raw": path}, "convert")
    _emit(opts, outcome)


@app.command()
@_guard
def train(
    ctx: typer.Context,
    dataset: Annotated[str, typer.Argument(metavar="DATASET", show_default=False,
                                           help="A convert artifact (directory or key prefix).")],
    policy: Annotated[str, typer.Option(
        help="Backbone: flow (pi0-style flow matching, Euler sampling) | diffusion (RDT-style "
             "diffusion transformer, DDPM/DDIM) | act (ACT-style chunking decoder, L1).")] = "flow",
    variant: Annotated[str, typer.Option(
        help="craft (VIB + torque) | base (joint positions) | vib (VIB + positions) | "
             "force (torque, no VIB) | factr (torque token, images blurred by a decaying "
             "Gaussian curriculum).")] = "craft",
    steps: Annotated[int | None, typer.Option(
        min=1, show_default=False, help="Optimizer steps (default: the TrainConfig default).")] = None,
    seed: Annotated[int, typer.Option(min=0, help="Training seed.")] = 0,
    resume: Annotated[bool, typer.Option(
        help="Continue from the last checkpoint of an interrupted run of the same config.")] = False,
    device: Annotated[str, typer.Option(
        help="auto (CUDA when present, else CPU) | cpu | cuda | cuda:N. Not in the cache key.")
    ] = "auto",
    base: Annotated[str | None, typer.Option(
        show_default=False, help="A pretrain artifact (craft pretrain) to fine-tune from.")] = None,
    from_scratch: Annotated[bool, typer.Option(
        "--from-scratch", help="Start from a random initialisation (the default without "
                               "--base; refuses --base).")] = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Fine-tune a VLA-style policy on DATASET (the VIB curriculum of CRAFT for variant craft).

    Per-step metrics (loss, task loss, KL, lambda) and the modality-reliance diagnostic go to
    files in the artifact; checkpoints load without pickle. --resume and --device are not part
    of the cache key. Other TrainConfig fields (ema, lr_schedule, blur_*) are set in a recipe's
    [train.options]. Prints the checkpoint's path.
    """
    opts = _options(ctx, cache_dir, json_, verbose)
    if base is not None and from_scratch:
        raise BadInput("--base and --from-scratch exclude each other")
    path = _artifact(_cache(opts), dataset, "convert", "DATASET")
    inputs: dict[str, Any] = {"dataset": path}
    if base is not None:
        inputs["base"] = _artifact(_cache(opts), base, "pretrain", "--base")
    runtime: dict[str, Any] = {"resume": resume}
    if device != "auto":  # the stage's own default
        runtime["device"] = device
    outcome = _run_stage(opts, "train", {"policy": policy, "variant": variant, "steps": steps,
                                         "seed": seed}, inputs,
                         f"train {policy}/{variant}", **runtime)
    _emit(opts, outcome)


@app.command()
@_guard
def pretrain(
    ctx: typer.Context,
    datasets: Annotated[list[str], typer.Argument(metavar="DATASET...", show_default=False,
                                                  help="Convert artifacts, one per task.")],
    policy: Annotated[str, typer.Option(help="Backbone: flow | diffusion | act.")] = "flow",
    steps: Annotated[int | None, typer.Option(
        min=1, show_default=False, help="Optimizer steps (default: the PretrainConfig default).")
    ] = None,
    seed: Annotated[int, typer.Option(min=0, help="Training seed.")] = 0,
    resume: Annotated[bool, typer.Option(
        help="Continue from the last checkpoint of an interrupted run of the same config.")] = False,
    device: Annotated[str, typer.Option(help="auto | cpu | cuda | cuda:N.")] = "auto",
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Pretrain the base model on every DATASET with vision, language and joint positions only
    (no force, no VIB), as the VLAs the paper fine-tunes. `craft train --base` starts from it.
    Prints the checkpoint's path."""
    opts = _options(ctx, cache_dir, json_, verbose)
    cache = _cache(opts)
    paths = [_artifact(cache, d, "convert", "DATASET") for d in datasets]
    runtime: dict[str, Any] = {"resume": resume}
    if device != "auto":
        runtime["device"] = device
    outcome = _run_stage(opts, "pretrain", {"policy": policy, "steps": steps, "seed": seed},
                         {"datasets": paths}, f"pretrain {policy}", **runtime)
    _emit(opts, outcome)


@app.command("eval")
@_guard
def evaluate(
    ctx: typer.Context,
    ckpt: Annotated[str, typer.Argument(metavar="CKPT", show_default=False,
                                        help="A train artifact (directory or key prefix).")],
    task: Annotated[str | None, typer.Option(
        show_default=False, help="Task to roll out (default: the task CKPT was trained on).")] = None,
    variant: Annotated[str, typer.Option(help="nominal | ood-object | ood-task.")] = "nominal",
    trials: Annotated[int | None, typer.Option(
        min=1, show_default=False, help="Rollouts (default: the task's count for the variant).")] = None,
    seed: Annotated[int, typer.Option(
        min=0, help="First trial seed (keep it disjoint from the collection seeds).")] = 1000,
    workers: Annotated[int, typer.Option(min=1, help="Parallel rollout processes (not in the key).")] = 1,
    backend: BackendOpt = "local", scheduler: SchedulerOpt = None,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Roll out CKPT closed-loop in simulation; success from the task's own check.

    Writes a record per trial and results.json with the success rate and its Wilson 95%
    interval. Prints the success rate, then the results artifact's path.
    """
    from craft_cli.pipeline import default_trials

    opts = _options(ctx, cache_dir, json_, verbose)
    cache = _cache(opts)
    path = _artifact(cache, ckpt, "train", "CKPT")
    task = task or _trained_task(cache, path)
    spec = _task(task)
    _check_variant(spec, variant)
    trials = trials or default_trials({task: spec}, task, variant)
    outcome = _run_stage(opts, "eval", {"task": task, "variant": variant, "trials": trials,
                                        "seed": seed}, {"checkpoint": path},
                         f"eval {task} @ {variant}", workers=workers,
                         **_backend_runtime(backend, scheduler))
    _emit(opts, outcome)


def _trained_task(cache: Cache, artifact: Path) -> str:
    """The collect task upstream of a checkpoint, found by walking the manifests' inputs."""
    from craft_cli.cache import read_manifest

    path: Path | None = artifact
    for _ in range(8):
        manifest = read_manifest(path) if path is not None else None
        if manifest is None:
            break
        task = (manifest.get("config") or {}).get("task")
        if isinstance(task, str):
            return task
        refs = [v for v in (manifest.get("inputs") or {}).values() if isinstance(v, dict)]
        if not refs:
            break
        ref = Path(refs[0]["path"])
        path = ref if ref.is_absolute() else cache.root / ref
    raise BadInput(f"cannot tell which task {artifact} was trained on; pass --task")


@app.command()
@_guard
def report(
    ctx: typer.Context,
    results: Annotated[list[str], typer.Argument(metavar="RESULTS...", show_default=False,
                                                 help="Eval artifacts (directories or key prefixes).")],
    out: Annotated[Path | None, typer.Option(
        show_default=False, help="Also copy the report's files into this directory.")] = None,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Write a Markdown report and PNG plots: success per variant with Wilson intervals,
    training curves. Prints the report artifact's path."""
    opts = _options(ctx, cache_dir, json_, verbose)
    cache = _cache(opts)
    paths = [_artifact(cache, r, "eval", "RESULTS") for r in results]
    outcome = _run_stage(opts, "report", {}, {"results": paths}, "report")
    extra = {}
    if out is not None:
        _export(outcome.path, out)
        extra["exported"] = str(out.absolute())
        print(f"copied the report to {out}", file=sys.stderr)
    _emit(opts, outcome, extra)


def _export(artifact: Path, out: Path) -> None:
    import shutil

    try:
        shutil.copytree(artifact, out, dirs_exist_ok=True)
    except OSError as exc:
        raise BadInput(f"--out {out}: cannot copy the report there: {exc}") from None


# --------------------------------------------------------------------------------------------
# craft run


@app.command()
@_guard
def run(
    ctx: typer.Context,
    recipe: Annotated[Path, typer.Argument(metavar="RECIPE.toml", show_default=False,
                                           help="A recipe file (see recipes/quickstart.toml).")],
    dry_run: Annotated[bool, typer.Option(
        "--dry-run", help="Show each stage's key and hit/miss (with the reason); run nothing.")] = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Run the whole chain of a recipe, every stage through the cache.

    collect (per task) -> convert -> train (per policy x variant x seed) -> eval (per checkpoint x
    eval variant) -> report. A second run of the same recipe is all cache hits; changing one
    field re-runs exactly the stages downstream of it. Prints the report's path last.
    """
    from craft_cli import pipeline
    from craft_cli.recipe import load_recipe

    opts = _options(ctx, cache_dir, json_, verbose)
    loaded = load_recipe(recipe)
    plan = pipeline.plan_recipe(loaded)
    cache = _cache(opts)
    if dry_run:
        _print_dry_run(opts, plan, pipeline.status(plan, cache))
        return
    from craft_cli.console import StageConsole

    with StageConsole() as ui:
        cache.log = ui.note
        outcomes = pipeline.execute(plan, cache, _ConsoleReporter(ui))
    final = outcomes[-1]
    steps = [{"id": s.id, "stage": s.stage, "key": o.key, "hit": o.hit, "artifact": str(o.path)}
             for s, o in zip(plan.steps, outcomes)]
    built = sum(not o.hit for o in outcomes)
    print(f"{len(outcomes)} stages: {built} built, {len(outcomes) - built} cached", file=sys.stderr)
    _emit(opts, final, {"steps": steps} if opts.json else None)


class _ConsoleReporter:
    def __init__(self, ui: Any):
        self.ui = ui

    def progress(self, step: Any) -> Any:
        return self.ui.progress(step.id)

    def done(self, step: Any, outcome: Any) -> None:
        self.ui.finished(step.id, outcome)


def _print_dry_run(opts: Options, plan: Any, statuses: list[Any]) -> None:
    from craft_cli.cache import KEY_PREFIX_LEN
    from craft_cli.console import stdout_table

    final = statuses[-1]
    if opts.json:
        typer.echo(json.dumps({"dry_run": True, "recipe": plan.recipe.source,
                               "skipped": list(getattr(plan, "skipped", [])),
                               "steps": [{"id": s.step.id, "stage": s.step.stage, "key": s.step.key,
                                          "hit": s.hit, "reason": s.reason, "artifact": str(s.path)}
                                         for s in statuses],
                               "artifact": str(final.path)}))
        return
    rows = [[s.step.stage, s.step.id, s.step.key[:KEY_PREFIX_LEN], "hit" if s.hit else "miss",
             s.reason] for s in statuses]
    stdout_table(["stage", "step", "key", "status", "reason"], rows)
    for skipped in getattr(plan, "skipped", []):
        typer.echo(f"skipped: {skipped}")
    misses = sum(not s.hit for s in statuses)
    typer.echo(f"{misses} of {len(statuses)} stages would run")
    typer.echo(str(final.path))


# --------------------------------------------------------------------------------------------
# craft cache ...


@cache_app.command("ls")
@_guard
def cache_ls(
    ctx: typer.Context,
    stage: Annotated[str | None, typer.Option(show_default=False, help="Only this stage.")] = None,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """List the cache's artifacts: stage, key prefix, config, size, created."""
    from craft_cli.cache import KEY_PREFIX_LEN
    from craft_cli.console import human_size, stdout_table

    opts = _options(ctx, cache_dir, json_, verbose)
    entries = _cache(opts).entries(stage)
    if opts.json:
        typer.echo(json.dumps([{"stage": e.stage, "key": e.key, "path": str(e.path),
                                "config": e.config, "size": e.size, "created": e.created,
                                "wall_s": e.wall_s} for e in entries]))
        return
    if not entries:
        print(f"no artifacts in {_cache(opts).root}", file=sys.stderr)
        return
    rows = [[e.stage, e.key[:KEY_PREFIX_LEN], _config_summary(e.config), human_size(e.size),
             _local_time(e.created)] for e in entries]
    stdout_table(["stage", "key", "config", "size", "created"], rows)


def _config_summary(config: dict[str, Any], width: int = 70) -> str:
    text = " ".join(f"{k}={v}" for k, v in config.items() if not isinstance(v, (dict, list)))
    return text if len(text) <= width else text[: width - 1] + "…"


def _local_time(iso: str) -> str:
    import datetime as dt

    try:
        return dt.datetime.fromisoformat(iso).astimezone().strftime("%Y-%m-%d %H:%M")
    except ValueError:
        return iso


@cache_app.command("verify")
@_guard
def cache_verify(
    ctx: typer.Context,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Re-hash every file of every artifact. A corrupt entry is named, moved to .corrupt/ (never
    used again; the next run rebuilds it) and the command exits 1."""
    opts = _options(ctx, cache_dir, json_, verbose)
    cache = _cache(opts)
    checked, problems = cache.verify()
    if opts.json:
        typer.echo(json.dumps({"checked": checked, "corrupt": [
            {"entry": p.entry, "path": str(p.path), "problem": p.message,
             "moved_to": str(p.moved_to) if p.moved_to else None} for p in problems]}))
    else:
        for p in problems:
            typer.echo(f"corrupt {p.entry}: {p.message} (moved to {p.moved_to}; it will be rebuilt)")
        typer.echo(f"verified {checked} artifacts: {checked - len(problems)} ok, "
                   f"{len(problems)} corrupt")
    if problems:
        from craft_cli.console import error_line

        error_line(f"{len(problems)} corrupt artifact(s): {', '.join(p.entry for p in problems)}")
        raise typer.Exit(1)


@cache_app.command("gc")
@_guard
def cache_gc(
    ctx: typer.Context,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="List what would go; delete nothing.")] = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Remove what is not a valid artifact: work dirs of crashed runs (their resumable partial
    work, too), entries that failed verify, directories without a manifest."""
    from craft_cli.console import human_size

    opts = _options(ctx, cache_dir, json_, verbose)
    cache = _cache(opts)
    doomed = cache.gc(dry_run=dry_run)
    total = sum(size for _, size, _ in doomed)
    if opts.json:
        typer.echo(json.dumps({"dry_run": dry_run, "bytes": total, "removed": [
            {"path": str(p), "bytes": size, "why": why} for p, size, why in doomed]}))
        return
    for path, size, why in doomed:
        typer.echo(f"{'would remove' if dry_run else 'removed'} {path} ({human_size(size)}, {why})")
    typer.echo(f"{'would free' if dry_run else 'freed'} {human_size(total)} "
               f"in {len(doomed)} item(s)")


# --------------------------------------------------------------------------------------------
# craft tasks


@app.command()
@_guard
def tasks(
    ctx: typer.Context,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """List the task registry: each task's variants, trial counts and instruction."""
    from craft_cli.console import stdout_table
    from craft_cli.pipeline import load_tasks

    opts = _options(ctx, cache_dir, json_, verbose)
    registry = load_tasks()
    if registry is None:
        raise CraftError("the task registry (stages.tasks.TASKS) is not available")
    items = [registry[name] for name in sorted(registry)]
    if opts.json:
        typer.echo(json.dumps({"tasks": [
            {"name": t.name, "variants": list(t.variants), "trials": dict(t.trials),
             "instruction": t.instruction, "torque_reveals": getattr(t, "torque_reveals", "")}
            for t in items]}))
        return
    rows = [[t.name, ", ".join(t.variants),
             ", ".join(f"{v} {n}" for v, n in dict(t.trials).items()), t.instruction]
            for t in items]
    stdout_table(["task", "variants", "trials", "instruction"], rows)


def main() -> None:
    """Console-script entry point (``craft``)."""
    # Offscreen rendering on headless machines (DESIGN.md); set before anything imports mujoco.
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the language model ships in a package
    # torch's OpenMP threads spin while waiting; on a shared 2-core machine that costs 5-50x
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        app()
    except CraftError as exc:  # raised outside a command (should not happen): same contract
        from craft_cli.console import error_line

        error_line(str(exc))
        sys.exit(exc.exit_code)


if __name__ == "__main__":
    main()
