"""The export commands of ``craft``: ``export lerobot`` (a dataset as a LeRobotDataset v3.0).

Registered on the Typer app's ``export`` group in :mod:`craft_cli.app`; the exporter
(:mod:`stages.data.lerobot`, with pyarrow and av) is imported inside the command.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from craft_cli.cache_files import read_manifest
from craft_cli.cli_common import (
    CacheDirOpt,
    JsonOpt,
    Options,
    VerboseOpt,
    guard,
    merge_options,
    open_cache,
    resolve_artifact,
)
from stages.common.errors import BadInput


@guard
def export_lerobot(
    ctx: typer.Context,
    dataset: Annotated[str, typer.Argument(
        metavar="DATASET", show_default=False,
        help="A convert artifact (directory or key prefix) or a dataset.hdf5 file.")],
    out: Annotated[Path, typer.Option(
        "--out", show_default=False,
        help="The directory to write (new, or empty; --force replaces one).")],
    codec: Annotated[str, typer.Option(
        help="Video codec: h264 (libx264, plays everywhere) or av1 (libsvtav1, LeRobot's "
             "default).")] = "h264",
    crf: Annotated[int, typer.Option(
        min=0, max=51, help="Video quality, lower is better (0: lossless; h264 then needs a "
                            "High 4:4:4 decoder). The default is near-lossless.")] = 10,
    force: Annotated[bool, typer.Option(
        "--force", help="Replace --out if it exists and is not empty.")] = False,
    cache_dir: CacheDirOpt = None, json_: JsonOpt = False, verbose: VerboseOpt = False,
) -> None:
    """Write DATASET as a LeRobotDataset v3.0 directory (parquet + mp4, meta/info.json).

    Joint positions become observation.state, the applied torque observation.effort, tau_ext
    observation.tau_ext, the commands action, each camera a video, each demo's instruction its
    task (a stream the dataset lacks is left out); train demos come first, then valid
    (info.json's splits). `craft convert --from lerobot` reads it back. Built beside --out and
    renamed into place at the end. Needs `pip install 'craft[lerobot]'`. Prints the
    directory's path.
    """
    from craft_cli.console import StageConsole
    from stages.data.lerobot import export_lerobot as run_export

    opts = merge_options(ctx, cache_dir, json_, verbose)
    source, artifact = _dataset_path(opts, dataset)
    if artifact is not None and out.absolute().is_relative_to(artifact):
        raise BadInput(f"--out {out}: inside the convert artifact {artifact}; choose a "
                       "directory outside the cache")
    with StageConsole() as ui:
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


def _dataset_path(opts: Options, ref: str) -> tuple[Path, Path | None]:
    """(the dataset file, its convert artifact or None): a file as given, else a convert
    artifact resolved as ``craft train`` resolves its DATASET."""
    from stages.data.schema import DATASET_FILE

    path = Path(ref)
    if path.is_file():
        return path, path.parent.absolute() if read_manifest(path.parent) is not None else None
    artifact = resolve_artifact(open_cache(opts), ref, "convert", "DATASET")
    return artifact / DATASET_FILE, artifact
