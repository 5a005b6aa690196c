"""The utility commands of ``craft``: ``cache ls``, ``cache verify``, ``cache gc`` and ``tasks``.

Registered on the Typer app (and its ``cache`` group) in :mod:`craft_cli.app`.
"""

from __future__ import annotations

import datetime as dt
import json
import sys
from typing import Annotated, Any

import typer

from craft_cli import pipeline
from craft_cli.cache.files import KEY_PREFIX_LEN
from craft_cli.commands.common import (
    CacheDirOpt,
    JsonOpt,
    VerboseOpt,
    flag,
    guard,
    merge_options,
    open_cache,
)
from stages.common.errors import BadInput

# --------------------------------------------------------------------------------------------
# craft cache ...


@guard
def cache_ls(
    ctx: typer.Context,
    stage: Annotated[str | None, typer.Option(show_default=False, help="Only this stage.")] = None,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """List the cache's artifacts: stage, key prefix, config, size, created."""
    from craft_cli.console import human_size, stdout_table

    opts = merge_options(ctx, cache_dir, json_, verbose)
    entries = open_cache(opts).entries(stage)
    if opts.json:
        typer.echo(json.dumps([{"stage": e.stage, "key": e.key, "path": str(e.path),
                                "config": e.config, "size": e.size, "created": e.created,
                                "wall_s": e.wall_s} for e in entries]))
        return
    if not entries:
        print(f"no artifacts in {open_cache(opts).root}", file=sys.stderr)
        return
    rows = [[e.stage, e.key[:KEY_PREFIX_LEN], _config_summary(e.config), human_size(e.size),
             _local_time(e.created)] for e in entries]
    stdout_table(["stage", "key", "config", "size", "created"], rows)


def _config_summary(config: dict[str, Any], width: int = 70) -> str:
    text = " ".join(f"{k}={v}" for k, v in config.items() if not isinstance(v, (dict, list)))
    return text if len(text) <= width else text[: width - 1] + "…"


def _local_time(iso: str) -> str:

    try:
        return dt.datetime.fromisoformat(iso).astimezone().strftime("%Y-%m-%d %H:%M")
    except ValueError:
        return iso


@guard
def cache_verify(
    ctx: typer.Context,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Re-hash every file of every artifact. A corrupt entry is named, moved to .corrupt/ (never
    used again; the next run rebuilds it) and the command exits 1; no cache there: exit 2."""
    opts = merge_options(ctx, cache_dir, json_, verbose)
    cache = open_cache(opts)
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


@guard
def cache_gc(
    ctx: typer.Context,
    dry_run: Annotated[bool, flag("--dry-run", help="List what would go; delete nothing.")] = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Remove what is not a valid artifact: work dirs of crashed runs (their resumable partial
    work, too), entries that failed verify, directories without a manifest, temp files.
    Nothing a symlink leads to outside the cache is touched; what could not be removed (a
    read-only cache) is named and the command exits 1."""
    from craft_cli.console import human_size

    opts = merge_options(ctx, cache_dir, json_, verbose)
    cache = open_cache(opts)
    cache.log = lambda message: print(message, file=sys.stderr)  # what gc leaves alone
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


@guard
def score(
    ctx: typer.Context,
    ckpt: Annotated[str, typer.Argument(metavar="CKPT", show_default=False,
                                        help="A train or pretrain artifact (directory or key "
                                             "prefix).")],
    dataset: Annotated[str, typer.Argument(metavar="DATASET", show_default=False,
                                           help="A convert artifact (or key prefix), or a "
                                                "dataset .hdf5 file.")],
    windows: Annotated[int, typer.Option(min=1, help="Windows scored, spread over the demos.")] = 64,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Score CKPT open-loop on DATASET's validation demos (the train split's if it has none):
    the largest joint error of its first predicted steps against the demos' own commands, and
    the error of holding the last command (the baseline a policy must beat), as every
    training's summary.json holds them."""
    from craft_cli.commands.common import resolve_artifact
    from craft_cli.commands.stages import resolve_dataset
    from stages.policy.monitor import rescore  # torch: only for this command

    opts = merge_options(ctx, cache_dir, json_, verbose)
    cache = open_cache(opts)
    try:
        path = resolve_artifact(cache, ckpt, "train", "CKPT")
    except BadInput as not_train:
        try:  # a base scores the same way
            path = resolve_artifact(cache, ckpt, "pretrain", "CKPT")
        except BadInput:
            raise not_train from None
    scores = rescore(path, resolve_dataset(cache, dataset, "DATASET"), windows)
    if opts.json:
        typer.echo(json.dumps(scores))
        return
    for key, value in scores.items():
        typer.echo(f"{key}: {value:.4g}" if isinstance(value, float) else f"{key}: {value}")


@guard
def tasks(
    ctx: typer.Context,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """List the task registry: each task's variants, trial counts and instruction."""
    from craft_cli.console import stdout_table

    opts = merge_options(ctx, cache_dir, json_, verbose)
    registry = pipeline.load_tasks()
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
