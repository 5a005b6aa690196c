"""The utility commands of ``craft``: ``cache ls``, ``verify``, ``gc``, ``pack``, ``unpack`` and
``tasks``.

Registered on the Typer app (and its ``cache`` group) in :mod:`craft_cli.app`.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from craft_cli import plans
from craft_cli.cache.files import KEY_PREFIX_LEN, is_whole, read_manifest
from craft_cli.cache.store import Cache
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
    """List the cache's artifacts: stage, key prefix, the settings that differ from the stage's
    defaults, what it was built from, size, created (--json: every field)."""
    from craft_cli.console import human_size, stdout_table

    opts = merge_options(ctx, cache_dir, json_, verbose)
    entries = open_cache(opts).entries(stage)
    if opts.json:
        typer.echo(json.dumps([{"stage": e.stage, "key": e.key, "path": str(e.path),
                                "config": e.config, "size": e.size, "created": e.created,
                                "wall_s": e.wall_s, "left_out": sorted(e.manifest.get("left_out")
                                                                       or {}),
                                "whole": is_whole(e.manifest)} for e in entries]))
        return
    if not entries:
        print(f"no artifacts in {open_cache(opts).root}", file=sys.stderr)
        return
    rows = [[e.stage, e.key[:KEY_PREFIX_LEN], _config_summary(e.stage, e.config),
             _inputs_summary(e.manifest), human_size(e.size) + _slim_note(e.manifest),
             _local_time(e.created)] for e in entries]
    stdout_table(["stage", "key", "settings (not the default)", "from", "size", "created"], rows)


def _slim_note(manifest: dict[str, Any]) -> str:
    """What an artifact unpacked from a bundle lacks, in the size column ("" for a built one)."""
    if not manifest.get("left_out"):
        return ""
    return " (record only)" if not manifest.get("files") else " (logs only)" if not is_whole(
        manifest) else " (no " + ", ".join(sorted({r.split("/")[0] for r in manifest[
            "left_out"]})) + ")"


@functools.cache
def _defaults(stage: str) -> dict[str, Any]:
    """The stage's config defaults as its manifests hold them (JSON), {} for an unknown stage."""
    from stages.common.settings import default
    from stages.registry import STAGES

    if stage not in STAGES:
        return {}
    cls = STAGES[stage].config_cls
    out = {}
    for f in dataclasses.fields(cls):
        value = default(cls, f.name)
        if value is not dataclasses.MISSING:  # a required field has none
            out[f.name] = json.loads(json.dumps(value, default=str))
    return out


def _config_summary(stage: str, config: dict[str, Any], width: int = 60) -> str:
    """The settings of ``config`` that differ from the stage's defaults, ``k=v`` each."""
    defaults = _defaults(stage)
    text = " ".join(f"{k}={v}" for k, v in config.items()
                    if k not in defaults or defaults[k] != v) or "defaults"
    return text if len(text) <= width else text[: width - 1] + "…"


def _inputs_summary(manifest: dict[str, Any]) -> str:
    """What an artifact was built from: its inputs' stages and key prefixes."""
    parts = []
    for value in (manifest.get("inputs") or {}).values():
        for v in (value if isinstance(value, list) else [value]):
            if isinstance(v, dict):  # an artifact's path is <stage>/<key>; a file's its own
                path = str(v.get("path", ""))
                stage = path.split("/")[0] if path.count("/") == 1 else "file"
                parts.append(f"{stage}/{str(v.get('key', '')).split(':')[-1][:8]}")
    return ", ".join(parts)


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
             "moved_to": str(p.moved_to) if p.moved_to else None,
             "kept_because": p.kept_because} for p in problems]}))
    else:
        for p in problems:
            if p.moved_to is not None:
                where = f"moved to {p.moved_to}; it will be rebuilt"
            elif p.kept_because is not None:
                where = f"not moved: {p.kept_because}; remove {p.path} by hand"
            else:
                where = "left where it is"
            typer.echo(f"corrupt {p.entry}: {p.message} ({where})")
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


@guard
def cache_pack(
    ctx: typer.Context,
    recipe: Annotated[Path, typer.Argument(metavar="RECIPE.toml", show_default=False,
                                           help="The recipe whose run to pack.")],
    bundle: Annotated[Path, typer.Argument(metavar="DIR", show_default=False,
                                           help="The bundle: created, or added to.")],
    lean: Annotated[bool, flag(
        "--lean", help="Only what the report's tables, claims and learning curves read: no "
                       "torque traces of the trials, no per-step training log (a few KB an "
                       "artifact).")] = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Pack what a recipe's run built into DIR, without the bytes: its evaluations (not their
    videos), the training logs of its policies and the record of every other stage; no
    dataset, no policy, no report. Packing again adds what was built since. `craft cache
    unpack DIR` puts it into another cache, where `craft run RECIPE` builds only the rest."""
    from craft_cli import recipe_suite
    from craft_cli.cache import bundle as bundle_mod
    from craft_cli.console import human_size

    opts = merge_options(ctx, cache_dir, json_, verbose)
    cache = open_cache(opts)
    plan = recipe_suite.plan(recipe_suite.load(recipe))
    built = [cache.artifact_dir(s.stage, s.key) for s in plan.steps]
    built = [p for p, s in zip(built, plan.steps) if (read_manifest(p) or {}).get("key") == s.key]
    done = bundle_mod.pack(built, bundle, lean=lean)
    if opts.json:
        typer.echo(json.dumps({"bundle": str(bundle.absolute()), "added": len(done.added),
                               "present": len(done.present), "added_bytes": done.added_bytes}))
        return
    typer.echo(f"packed {len(done.added)} artifact(s) into {bundle} ({human_size(done.added_bytes)}"
               f"); {len(done.present)} were there; {len(plan.steps) - len(built)} of the "
               f"recipe's {len(plan.steps)} steps are not built")


@guard
def cache_unpack(
    ctx: typer.Context,
    bundle: Annotated[Path, typer.Argument(metavar="DIR", show_default=False,
                                           help="A bundle `craft cache pack` wrote.")],
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Put a bundle's artifacts into the cache, each checked against its manifest first (a
    truncated or altered archive is refused by name); what the cache has is kept."""
    from craft_cli.cache import bundle as bundle_mod

    opts = merge_options(ctx, cache_dir, json_, verbose)
    done = bundle_mod.unpack(open_cache(opts), bundle)
    if opts.json:
        typer.echo(json.dumps({"added": done.added, "present": done.present}))
        return
    typer.echo(f"unpacked {len(done.added)} artifact(s) into {open_cache(opts).root}; "
               f"{len(done.present)} were there")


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
    registry = plans.load_tasks()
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


@guard
def view(
    ctx: typer.Context,
    dataset: Annotated[str, typer.Argument(metavar="DATASET", show_default=False,
                                           help="A convert artifact (or key prefix), or a "
                                                "dataset .hdf5 file.")],
    episode: Annotated[int, typer.Option(min=0, help="The episode: its index among the "
                                                     "dataset's demos, in order.")] = 0,
    out: Annotated[Path | None, typer.Option(
        show_default=False, help="The HTML page to write (default: "
                                 "view_<dataset>_<episode>.html here).")] = None,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Look at one episode of DATASET: a self-contained HTML page (open it in a browser) with
    the cameras under a time slider and, on the same time axis, the joint positions, the
    torque, the external torque, the actions and the operator's phases (read from the
    recording the dataset was converted from, when the cache holds it). Prints the page's
    path."""
    from craft_cli.commands.stages import resolve_dataset
    from stages.data.schema import dataset_file
    from stages.data.view import write_episode_page

    opts = merge_options(ctx, cache_dir, json_, verbose)
    cache = open_cache(opts)
    path = dataset_file(resolve_dataset(cache, dataset, "DATASET"))
    phases = _recorded_phases(cache, path, episode)
    name = path.parent.name[:8] if read_manifest(path.parent) else path.stem
    page = write_episode_page(path, out or Path(f"view_{name}_{episode}.html"), episode,
                              phases)
    if opts.json:
        typer.echo(json.dumps({"page": str(page.absolute()), "phases": len(phases or [])}))
        return
    typer.echo(str(page.absolute()))


def _recorded_phases(cache: Cache, dataset: Path, episode: int) -> list[tuple[float, str]] | None:
    """The operator's phases of an episode of a convert artifact, from the raw episode of the
    collect it was converted from (None where the cache does not hold it, or for a file)."""
    import h5py

    from stages.data import raw
    from stages.data.view import episode_names

    manifest = read_manifest(dataset.parent)
    raw_input = ((manifest or {}).get("inputs") or {}).get("raw")
    source = cache.find(raw_input["key"], "collect") if isinstance(raw_input, dict) else None
    if source is None:
        return None
    names = episode_names(dataset)
    if not 0 <= episode < len(names):
        return None  # write_episode_page names the range
    with h5py.File(dataset, "r") as f:
        seed = int(f[f"data/{names[episode]}"].attrs["seed"])
    attrs = raw.read_attrs(raw.episode_path(source / "episodes", seed)) or {}
    phases = attrs.get("phases")
    if isinstance(phases, str):
        phases = json.loads(phases)
    return [(float(t), str(p)) for t, p in phases] if phases else None
