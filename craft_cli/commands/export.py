"""The export commands of ``craft``: ``export lerobot`` (a dataset as a LeRobotDataset v3.0),
``export policy`` (a pretrain or train artifact copied out of the cache, e.g. into ``models/``).

Registered on the Typer app's ``export`` group in :mod:`craft_cli.app`; the exporter
(:mod:`stages.data.interop.lerobot`, with pyarrow and av) is imported inside the command.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer

from craft_cli.cache.files import (
    CACHEDIR_TAG,
    MANIFEST,
    cheap_check,
    is_whole,
    read_manifest,
    safe_member,
    sha256_file,
    without,
)
from craft_cli.commands.common import (
    CacheDirOpt,
    JsonOpt,
    Options,
    VerboseOpt,
    flag,
    guard,
    merge_options,
    open_cache,
    resolve_artifact,
)
from stages.common.errors import BadInput
from stages.common.files import temp_name

WRITE_ERRNOS = {errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOSPC, errno.EDQUOT}


@guard
def export_lerobot(
    ctx: typer.Context,
    dataset: Annotated[str, typer.Argument(
        metavar="DATASET", show_default=False,
        help="A convert artifact (directory or key prefix) or a dataset.hdf5 file.")],
    out: Annotated[Path, typer.Option(
        "--out", show_default=False,
        help="The directory to write, outside any cache (new, or empty; --force replaces a "
             "previous export).")],
    codec: Annotated[str, typer.Option(
        help="Video codec: h264 (libx264, plays everywhere) or av1 (libsvtav1, LeRobot's "
             "default).")] = "h264",
    crf: Annotated[int, typer.Option(
        min=0, max=51, help="Video quality, lower is better (0: lossless; h264 then needs a "
                            "High 4:4:4 decoder). The default is near-lossless.")] = 10,
    force: Annotated[bool, flag(
        "--force", help="Replace --out if it is a previous export.")] = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Write DATASET as a LeRobotDataset v3.0 directory (parquet + mp4, meta/info.json).

    The joint positions and then the fingers' become observation.state (9 wide), the applied
    torque observation.effort, tau_ext observation.tau_ext, the commands action, each camera a
    video, each demo's instruction its task (a stream the dataset lacks is left out); train demos come first, then valid
    (info.json's splits). `craft convert --from lerobot` reads it back. Built beside --out and
    renamed into place at the end. Needs `pip install 'craft[lerobot]'`. Prints the
    directory's path.
    """
    from craft_cli.console import StageConsole
    from stages.data.interop.lerobot import export_lerobot as run_export

    opts = merge_options(ctx, cache_dir, json_, verbose)
    source, artifact = _dataset_path(opts, dataset)
    if artifact is not None and out.absolute().is_relative_to(artifact):
        raise BadInput(f"--out {out}: inside the convert artifact {artifact}; choose a "
                       "directory outside the cache")
    from stages.data.interop.lerobot_format import INFO_PATH

    check_out(out, force, INFO_PATH, "LeRobot export")
    with StageConsole() as ui, unwritable(out):
        summary = run_export(source, out, codec=codec, crf=crf, force=force,
                             progress=ui.progress("export lerobot"))
    if opts.json:
        typer.echo(json.dumps(summary.as_dict()))
        return
    typer.echo(f"episodes: {summary.episodes}")
    typer.echo(f"frames: {summary.frames}")
    typer.echo(f"tasks: {len(summary.tasks)}")
    typer.echo(f"fps: {summary.fps}")
    typer.echo(f"splits: {', '.join(f'{k} {v}' for k, v in summary.splits.items())}")
    typer.echo(f"video: {summary.codec} crf {summary.crf}")
    typer.echo(str(summary.out))


# what --slim leaves out of a policy export: nothing a rollout or a fine-tune from it reads
SLIM_LEFT_OUT = ("snapshots/", "metrics.jsonl")


def slim_manifest(manifest: dict) -> dict:
    """``manifest`` listing only the files a slim export keeps; what it leaves out (and its
    sizes) under ``left_out``, so the copy still checks whole and says what it lacks."""
    return without(manifest, lambda rel: not any(
        rel == p or (p.endswith("/") and rel.startswith(p)) for p in SLIM_LEFT_OUT))


def _copy_artifact(source: Path, manifest: dict, out: Path, slim: bool = False,
                   execution: dict[str, Any] | None = None) -> None:
    """The artifact's files as its manifest lists them, and the manifest, copied beside
    ``out`` and renamed into place (a previous export there replaced); ``slim``: without
    :data:`SLIM_LEFT_OUT`, the manifest rewritten to list what was copied; ``execution``:
    written as :data:`EXECUTION` and listed in the manifest (so the copy still checks whole as
    an input; the key stays the policy's: the file sets only `craft eval`'s defaults, and those
    enter an evaluation's key as its settings)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    temp = temp_name(out)
    listed = slim_manifest(manifest) if slim else manifest
    try:
        for rel in (*listed["files"], MANIFEST):
            target = safe_member(temp, rel)
            if target is None:  # cheap_check has refused such a manifest already
                raise BadInput(f"{source}: manifest entry {rel!r} leads out of the artifact")
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source / rel, target)  # mtimes too: the manifest records them
        if execution is not None:
            target = temp / EXECUTION
            target.write_text(json.dumps(execution, indent=2, sort_keys=True) + "\n")
            st = target.stat()
            files = {**listed["files"], EXECUTION: {
                "mtime_ns": st.st_mtime_ns, "sha256": sha256_file(target), "size": st.st_size}}
            listed = {**listed, "files": files}
            if "total_bytes" in listed:
                listed["total_bytes"] = sum(int(m["size"]) for m in files.values())
        if slim or execution is not None:
            (temp / MANIFEST).write_text(json.dumps(listed, indent=2, sort_keys=True) + "\n")
        if out.exists():
            shutil.rmtree(out)
        os.replace(temp, out)
    finally:
        shutil.rmtree(temp, ignore_errors=True)


@contextlib.contextmanager
def unwritable(out: Path) -> Iterator[None]:
    """An OSError writing the export (a read-only or full filesystem, no permission) as the
    one-line BadInput naming --out, not an internal error; what was half-written is the
    writer's to remove (each builds beside --out and renames)."""
    try:
        yield
    except OSError as e:
        if isinstance(e, (FileNotFoundError, IsADirectoryError)) or e.errno not in WRITE_ERRNOS:
            raise
        raise BadInput(f"--out {out}: cannot write there ({e.strerror or e})") from None


def check_out(out: Path, force: bool, marker: str, what: str) -> None:
    """BadInput unless ``out`` may be written: outside any craft cache (a directory with a
    CACHEDIR.TAG, or below one), new or empty, or under ``force`` a previous export (it holds
    ``marker``): --force replaces an export, never a directory of anything else."""
    out = out.absolute()
    cache = next((p for p in (out, *out.parents) if (p / CACHEDIR_TAG).is_file()), None)
    if cache is not None:
        raise BadInput(f"--out {out}: inside the craft cache {cache}; choose a directory "
                       "outside it")
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out {out}: exists and is not a directory")
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not force:
        raise BadInput(f"--out {out}: exists and is not empty (--force replaces a previous "
                       f"{what})")
    if not (out / marker).is_file():
        raise BadInput(f"--out {out}: --force replaces a previous {what} (a directory holding "
                       f"{marker}), and this one holds none; choose another directory")


def _dataset_path(opts: Options, ref: str) -> tuple[Path, Path | None]:
    """(the dataset file, its convert artifact or None): a file as given, else a convert
    artifact resolved as ``craft train`` resolves its DATASET."""
    from stages.data.schema import DATASET_FILE

    path = Path(ref)
    if path.is_file():
        return path, path.parent.absolute() if read_manifest(path.parent) is not None else None
    artifact = resolve_artifact(open_cache(opts), ref, "convert", "DATASET")
    return artifact / DATASET_FILE, artifact


def _policy_stages() -> tuple[str, ...]:
    """The stages whose artifact is a policy (``craft export policy`` copies one)."""
    from stages.registry import STAGES

    return tuple(s.name for s in STAGES.values() if s.makes_policy)


# what an export from an eval artifact records of how the policy was rolled out: `craft eval`
# of the exported directory takes these as its defaults (an option given overrides each)
EXECUTION = "execution.json"
EXECUTION_KEYS = ("action_steps", "sample_steps", "temporal_ensemble")


def _evaluated(opts: Options, ref: str) -> tuple[Path, dict[str, Any]] | None:
    """(the train artifact an eval artifact rolled out, what execution.json records) where
    ``ref`` is an eval artifact (directory or key prefix), else None."""
    manifest = read_manifest(Path(ref)) if Path(ref).is_dir() else None
    if manifest is not None and manifest.get("stage") != "eval":
        return None
    cache = open_cache(opts)
    if manifest is None:
        try:
            source = resolve_artifact(cache, ref, "eval", "ARTIFACT")
        except BadInput:
            return None
        manifest = read_manifest(source)
    else:
        source = Path(ref).absolute()
    if manifest is None:
        return None
    config = manifest.get("config") or {}
    if config.get("snapshot"):
        raise BadInput(f"ARTIFACT {ref}: an evaluation of the snapshot at step "
                       f"{config['snapshot']}; export the final policy's evaluation")
    checkpoint = (manifest.get("inputs") or {}).get("checkpoint") or {}
    path = cache.root / str(checkpoint.get("path", ""))
    policy = read_manifest(path)
    if policy is None or not is_whole(policy):
        raise BadInput(f"ARTIFACT {ref}: the policy it rolled out ({checkpoint.get('path')}) "
                       f"is not in the cache {cache.root}" + (
                           " (only its logs, unpacked from a bundle: `craft run` of its "
                           "recipe trains it again)" if policy is not None else ""))
    try:
        results = json.loads((source / "results.json").read_text())
    except (OSError, ValueError):
        results = {}
    execution = {k: config[k] for k in EXECUTION_KEYS if k in config}
    execution["evaluated"] = {
        "eval_key": manifest.get("key"), "task": config.get("task"),
        "variant": config.get("variant"), "split": config.get("split"),
        "seed": config.get("seed"), "trials": results.get("trials"),
        "successes": results.get("successes")}
    return path, execution


def read_execution(policy: Path) -> dict[str, Any]:
    """What an exported policy's execution.json records ({} where there is none)."""
    try:
        data = json.loads((policy / EXECUTION).read_text())
    except (OSError, ValueError):
        return {}
    return {k: data[k] for k in EXECUTION_KEYS if k in data} if isinstance(data, dict) else {}


def execution_defaults(ctx: typer.Context, policy: Path) -> dict[str, Any]:
    """How an exported policy was evaluated (its execution.json, ``craft export policy EVAL``),
    for the settings not given on the command line; said on stderr."""
    def given(key: str) -> bool:  # on the command line (typer's own click: compared by name)
        source = ctx.get_parameter_source(f"settings__{key}")
        return getattr(source, "name", "DEFAULT") not in ("DEFAULT", "DEFAULT_MAP")

    taken = {k: v for k, v in read_execution(policy).items() if not given(k)}
    if taken:
        said = ", ".join(f"{k} {v}" for k, v in taken.items())
        typer.echo(f"as evaluated ({policy.name}/{EXECUTION}): {said}", err=True)
    return taken


@guard
def export_policy(
    ctx: typer.Context,
    artifact: Annotated[str, typer.Argument(
        metavar="ARTIFACT", show_default=False,
        help="A pretrain or train artifact (directory or key prefix), or an eval artifact: "
             "the policy it rolled out, with how (execution.json: its action_steps, "
             "sample_steps and temporal_ensemble, which `craft eval` of the export defaults "
             "to).")],
    out: Annotated[Path, typer.Option(
        "--out", show_default=False,
        help="The directory to write, outside any cache (new, or empty; --force replaces a "
             "previous export), e.g. models/<name>.")],
    force: Annotated[bool, flag(
        "--force", help="Replace --out if it is a previous export.")] = False,
    slim: Annotated[bool, flag(
        "--slim", help="Leave out the policies kept along training (snapshots/) and the "
             "per-step training log (metrics.jsonl): what a rollout or a fine-tune does not "
             "read (the manifest lists what was copied, and under left_out what was not).")
                    ] = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Copy a policy out of the cache: the artifact's files as its manifest lists them, the
    manifest too, so the copy is the same artifact under the same key.

    `craft train DATASET --base DIR` fine-tunes from a copied base and `craft eval DIR` rolls
    out a copied policy, on a machine that never built them; a fine-tune from it is keyed as
    one from the cached artifact. Built beside --out and renamed into place. Prints the
    directory's path.
    """
    opts = merge_options(ctx, cache_dir, json_, verbose)
    evaluated = _evaluated(opts, artifact)
    source = evaluated[0] if evaluated else _policy_artifact(opts, artifact)
    out = out.absolute()
    check_out(out, force, MANIFEST, "policy export")
    manifest = read_manifest(source)
    if manifest is None:  # _policy_artifact found a manifest: it went away since
        raise BadInput(f"{source}: not a craft artifact (no manifest.json)")
    problem = cheap_check(source, manifest)
    if problem is not None:
        raise BadInput(f"{source}: {problem}; rebuild it (craft cache verify names the damage)")
    with unwritable(out):
        _copy_artifact(source, manifest, out, slim, evaluated[1] if evaluated else None)
    kept = read_manifest(out) or manifest
    size = sum(int(m["size"]) for m in kept["files"].values())
    if opts.json:
        typer.echo(json.dumps({"path": str(out), "stage": manifest["stage"],
                               "key": manifest["key"], "bytes": size}))
        return
    typer.echo(f"stage: {manifest['stage']}")
    typer.echo(f"key: {manifest['key']}")
    typer.echo(f"size: {size / 1e6:.1f} MB")
    typer.echo(str(out))


def _policy_artifact(opts: Options, ref: str) -> Path:
    """A pretrain or train artifact, resolved as ``craft train --base`` resolves its base."""
    manifest = read_manifest(Path(ref)) if Path(ref).is_dir() else None
    stage = manifest.get("stage") if manifest is not None else None
    if stage in _policy_stages():
        return Path(ref).absolute()
    errors = []
    for stage in _policy_stages():
        try:
            return resolve_artifact(open_cache(opts), ref, stage, "ARTIFACT")
        except BadInput as exc:
            errors.append(str(exc))
    raise BadInput(f"ARTIFACT {ref}: not a pretrain or train artifact ({errors[-1]})")
