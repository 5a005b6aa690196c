"""An artifact as a person names it: a directory (or a file in one), a path relative to the
cache, or a prefix of its key (``craft cache ls``), for the command line and the API alike."""

from __future__ import annotations

from pathlib import Path

from craft_cli.cache.files import is_whole, read_manifest
from craft_cli.cache.store import Cache
from stages.common.errors import BadInput

DEFAULT_CACHE_DIR = ".craft"  # the cache of the command line and the API, unless told


def resolve_artifact(cache: Cache, ref: str, stage: str, what: str) -> Path:
    """Resolve a positional artifact argument: a directory (or a file in one), a path relative
    to the cache, or a key prefix of a ``stage`` artifact. BadInput unless it is a ``stage``
    artifact."""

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
    if not is_whole(manifest):
        raise BadInput(f"{what} {ref}: only the logs of this {stage} artifact are here (a "
                       "bundle's, `craft cache unpack`); `craft run` of its recipe builds it")
    # an artifact reached through a link (runs/<recipe>/<step>) by its own place in the cache:
    # what consumes it records that place (a report finds a result's checkpoint by it)
    return path.resolve() if path.is_symlink() else path.absolute()
