"""A run's results without the bytes: its evaluations and its training logs, packed to carry.

``craft cache pack RECIPE DIR`` writes every evaluation of the recipe's plan that the cache
holds, the training logs of its policies and the record of every other stage it built into
``DIR``: megabytes where the cache holds gigabytes (the datasets, the policies, the videos
stay behind). ``craft cache unpack DIR`` puts them into another cache; there ``craft run RECIPE``
builds only what is missing, and the report reads what was unpacked. A run that outlives one
machine (or is shared) travels this way::

    <bundle>/<stage>/<key[:16]>.tar.gz   one artifact: the files it keeps (:func:`slim`) and a
                                         manifest that lists them, and what was left out

An archive is written once (a temp name, then renamed) and never rewritten: packing again
adds what was built since, and the same artifact always packs to the same bytes (sorted
members, no times, no owners), so a bundle kept in git grows by its new files only.

What each stage keeps (:func:`slim`): an evaluation all but its videos, which leaves its
results whole: unpacked, it is a cache hit. A training run (pretraining too) its logs
(``metrics.jsonl``, ``reliance.jsonl``, ``summary.json``, ``config.json``): the report's
curves and tables read them, but they are no policy, so the cache never takes them for the
stage's output (``Cache.lookup`` refuses a slim artifact that is not whole); a step that
needs the policy trains it again, in place of the logs. Collect, convert and features keep
their manifest alone (what was built, from what, in how long: a run's cost table reads it).
A step whose output is cached needs nothing upstream (:func:`craft_cli.pipeline.needed`), so
the unpacked evaluations ask for neither their policies nor their data. The report is not
packed: it is rebuilt from the rest in seconds.

Unpacking checks every file of an archive against its manifest (sha256) before the artifact
appears, whole or not at all; a truncated or altered archive is refused by name, and an
artifact the cache already holds (whole or slim) is kept as it is.
"""

from __future__ import annotations

import gzip
import io
import json
import os
import shutil
import tarfile
import uuid
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from craft_cli.cache.files import (
    KEY_PREFIX_LEN,
    MANIFEST,
    hash_tree,
    read_manifest,
    safe_member,
    sha256_file,
    without,
)
from craft_cli.cache.store import Cache
from stages.common.errors import BadInput

ARCHIVE_SUFFIX = ".tar.gz"


@dataclass(frozen=True)
class Slim:
    """What an artifact of a stage keeps in a bundle."""

    keep: tuple[str, ...] | None = None  # the files kept (relative paths); None: all but ...
    leave_out: tuple[str, ...] = ()  # ... the files under these directories
    partial: bool = False  # True: what is kept is no longer the stage's output (no cache hit)

    def kept(self, rel: str) -> bool:
        if rel == MANIFEST:
            return False  # written anew
        if self.keep is not None:
            return rel in self.keep
        return not any(rel.startswith(d.rstrip("/") + "/") for d in self.leave_out)


RESULTS = "eval"  # the stage whose artifacts are a run's results (the report's inputs)
RECORD = Slim(keep=(), partial=True)  # the manifest alone: what was built, from what, how long


PER_STEP_LOG = "metrics.jsonl"  # a policy's log of every training step: its largest log
ATTACHMENTS = ("videos",)  # what no bundle keeps of an evaluation
LEAN_ATTACHMENTS = (*ATTACHMENTS, "traces")  # ... and what a lean one leaves out too


def slim(stage: str, lean: bool = False) -> Slim | None:
    """What an artifact of ``stage`` keeps in a bundle (None: it is not packed): the results
    all but their videos; a policy (a stage that ``makes_policy``) its logs, its summary and
    its config; the report nothing (it is rebuilt from the results); any other stage its
    manifest, a :data:`RECORD`. ``lean``: only what the report's tables, claims and
    learning curves read: no torque traces of the trials, no per-step training log (the
    report's loss and λ curves and its torque figure then draw the rest)."""
    from stages.registry import get_stage

    impl = get_stage(stage)
    if stage == RESULTS:
        return Slim(leave_out=LEAN_ATTACHMENTS if lean else ATTACHMENTS)
    if "results" in impl.inputs:
        return None
    if impl.makes_policy:
        logs = tuple(log for log in impl.logs({}) if not (lean and log == PER_STEP_LOG))
        return Slim(keep=(*logs, "summary.json", "config.json"), partial=True)
    return RECORD


def slim_manifest(manifest: Mapping[str, Any], lean: bool = False) -> dict[str, Any]:
    """``manifest`` as a bundle stores it (:func:`craft_cli.cache.files.without`): its files
    only those :func:`slim` keeps, the others under ``left_out``, ``partial`` where what is
    kept is no longer the stage's output. The same for an artifact packed twice."""
    rule = slim(str(manifest["stage"]), lean)
    if rule is None:
        raise BadInput(f"{manifest['stage']} artifacts are not packed")
    return without(manifest, rule.kept, partial=rule.partial)


def archive_path(bundle: Path, stage: str, key: str) -> Path:
    return Path(bundle) / stage / f"{key[:KEY_PREFIX_LEN]}{ARCHIVE_SUFFIX}"


# --------------------------------------------------------------------------------------------
# pack


@dataclass
class Packed:
    """What :func:`pack` did: the archives written and those the bundle already had."""

    added: list[Path] = field(default_factory=list)
    present: list[Path] = field(default_factory=list)

    @property
    def added_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.added)


def pack(artifacts: Iterable[Path], bundle: Path, lean: bool = False) -> Packed:
    """Pack the artifact directories ``artifacts`` into ``bundle``, each as its stage's
    :func:`slim` says (the report is left out; ``lean``: the lean rule); archives already
    there are kept."""
    done = Packed()
    for path in artifacts:
        manifest = read_manifest(path)
        if manifest is None:
            raise BadInput(f"{path}: not an artifact of a craft cache (no {MANIFEST})")
        if slim(str(manifest.get("stage"))) is not None:
            _pack_one(path, manifest, bundle, done, lean)
    return done


def _pack_one(path: Path, manifest: Mapping[str, Any], bundle: Path, done: Packed,
              lean: bool) -> None:
    target = archive_path(bundle, str(manifest["stage"]), str(manifest["key"]))
    if target.is_file():
        done.present.append(target)
        return
    stored = slim_manifest(manifest, lean)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as raw, \
                gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz, \
                tarfile.open(fileobj=gz, mode="w", format=tarfile.PAX_FORMAT) as tar:
            _add_bytes(tar, MANIFEST, json.dumps(stored, indent=2, sort_keys=True).encode())
            for rel in sorted(stored["files"]):
                source = safe_member(path, rel)
                if source is None or not source.is_file():
                    raise BadInput(f"{path}: {rel} is in its manifest but not there; run "
                                   "`craft cache verify`")
                _add_bytes(tar, rel, source.read_bytes())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    done.added.append(target)


def _add_bytes(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mode, info.mtime = len(data), 0o644, 0
    tar.addfile(info, io.BytesIO(data))


# --------------------------------------------------------------------------------------------
# unpack


@dataclass
class Unpacked:
    """What :func:`unpack` did: the artifacts it put into the cache and those it had."""

    added: list[str] = field(default_factory=list)  # "<stage>/<key16>"
    present: list[str] = field(default_factory=list)


def archives(bundle: Path) -> list[Path]:
    """The archives of ``bundle``, sorted (BadInput when it is no bundle)."""
    bundle = Path(bundle)
    if not bundle.is_dir():
        raise BadInput(f"{bundle}: no such directory (a bundle `craft cache pack` wrote)")
    found = sorted(p for p in bundle.glob(f"*/*{ARCHIVE_SUFFIX}") if p.is_file())
    if not found:
        raise BadInput(f"{bundle}: no <stage>/<key>{ARCHIVE_SUFFIX} archives in it; is it a "
                       "bundle `craft cache pack` wrote?")
    return found


def unpack(cache: Cache, bundle: Path) -> Unpacked:
    """Put every artifact of ``bundle`` that ``cache`` lacks into it, each checked first."""
    done = Unpacked()
    cache.ensure_root()
    for archive in archives(bundle):
        stage, prefix = archive.parent.name, archive.name[:-len(ARCHIVE_SUFFIX)]
        name = f"{stage}/{prefix}"
        if read_manifest(cache.root / stage / prefix) is not None:
            done.present.append(name)  # whole or slim: what the cache has stays
            continue
        work = cache.root / ".work" / f"unpack-{stage}-{prefix}-{uuid.uuid4().hex[:8]}"
        try:
            manifest = _extract(archive, work)
            if manifest.get("stage") != stage or not str(manifest.get("key", "")).startswith(prefix):
                raise BadInput(f"{archive}: its manifest is of {manifest.get('stage')}/"
                               f"{str(manifest.get('key'))[:KEY_PREFIX_LEN]}, not {name}")
            _check_files(archive, work, manifest)
            installed = cache.install(stage, str(manifest["key"]), work)
        finally:
            if work.exists():
                shutil.rmtree(work, ignore_errors=True)
        (done.added if installed else done.present).append(name)
    return done


def _extract(archive: Path, work: Path) -> dict[str, Any]:
    work.mkdir(parents=True)
    try:
        with tarfile.open(archive, mode="r:gz") as tar:
            tar.extractall(work, filter="data")
    except (tarfile.TarError, OSError, EOFError) as exc:
        raise BadInput(f"{archive}: not a readable archive ({exc}); it is truncated or "
                       "altered: pack it again from a cache that has the artifact") from None
    manifest = read_manifest(work)
    if manifest is None:
        raise BadInput(f"{archive}: holds no {MANIFEST}")
    return manifest


def _check_files(archive: Path, work: Path, manifest: Mapping[str, Any]) -> None:
    files = manifest.get("files") or {}
    for rel, meta in files.items():
        path = safe_member(work, rel)
        if path is None or not path.is_file():
            raise BadInput(f"{archive}: {rel} is in its manifest but not in the archive")
        if sha256_file(path) != meta.get("sha256"):
            raise BadInput(f"{archive}: {rel} does not match its manifest's sha256")
        if isinstance(meta.get("mtime_ns"), int):  # as built: an input check need not re-hash
            os.utime(path, ns=(meta["mtime_ns"], meta["mtime_ns"]))
    extra = sorted(set(hash_tree(work)) - set(files) - {MANIFEST})
    if extra:
        raise BadInput(f"{archive}: {extra[0]} is not in its manifest")
