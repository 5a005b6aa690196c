"""The content-addressed stage cache (its contract: docs/ARCHITECTURE.md).

Layout of a cache directory::

    <cache>/CACHEDIR.TAG                   marks the directory as a craft cache (gc refuses without it)
    <cache>/<stage>/<key[:16]>/            one artifact: the stage's files + manifest.json (written
                                           last, in the work dir, which is then renamed here)
    <cache>/.work/<stage>-<key>/           the work dir a stage writes into; kept after a crash (resume)
    <cache>/.locks/<key>.lock              fcntl.flock: one run of a key at a time
    <cache>/.corrupt/                      entries that failed `verify`, kept for inspection until gc

The key of a stage run is the sha256 of the canonical JSON of :func:`key_material`: the stage
name, its schema version, ``asdict(config)``, the *keys* of its input artifacts (read from their
manifests; a plain file given as an input, a user's dataset, is keyed by its content:
``sha256:<hex>``, :func:`craft_cli.cache.files.file_key`; a user's dataset directory, given as
a :class:`~craft_cli.cache.files.ContentDir`, by the content of its files: ``sha256-tree:<hex>``,
:func:`craft_cli.cache.files.tree_key`), the package version and a digest of
the package source. Because an input's digest is
its upstream key, every key of a pipeline can be computed before anything runs (``--dry-run``).
Nothing outside the root is deleted or hashed (symlinks are not followed out of it), and an
input is checked against its manifest before a stage reads it (:mod:`craft_cli.cache.checks`).

A stage function has the signature ``run(config, inputs, out_dir, progress=None, **runtime)``;
the cache takes it as an argument, so this module imports no stage.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import shutil
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from craft_cli.cache.checks import check_writable, failure_message, refuse_changed_input
from craft_cli.cache.files import (
    CACHEDIR_TAG,
    KEY_PREFIX_LEN,
    MANIFEST,
    MANIFEST_FORMAT,
    TAG_TEXT,
    ContentDir,
    cheap_check,
    cpu_seconds,
    file_key,
    file_lock,
    hash_tree,
    inside,
    is_whole,
    read_manifest,
    read_summary,
    temp_debris,
    timestamp_now,
    tree_key,
    write_json_atomic,
)
from craft_cli.cache.keys import canonical_json, key_material
from craft_cli.cache.maintenance import CacheMaintenance
from stages.common.errors import BadInput, CraftError, StageFailed
from stages.common.stage import Reuse

StageFn = Callable[..., Any]
InputPaths = Mapping[str, "Path | Sequence[Path]"]


# --------------------------------------------------------------------------------------------
# the cache


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What :meth:`Cache.run` did: the artifact directory, its key, and whether it was a hit."""

    path: Path
    key: str
    hit: bool
    stage: str

    @property
    def summary(self) -> dict[str, Any]:
        return read_summary(self.path)


class Cache(CacheMaintenance):
    """A stage cache rooted at ``root`` (created on first write)."""

    def __init__(self, root: Path | str, log: Callable[[str], None] | None = None):
        self.root = Path(root).absolute()
        self.log = log or (lambda message: None)

    # -- paths ---------------------------------------------------------------------------------
    def artifact_dir(self, stage: str, key: str) -> Path:
        return self.root / stage / key[:KEY_PREFIX_LEN]

    def work_dir(self, stage: str, key: str) -> Path:
        return self.root / ".work" / f"{stage}-{key}"

    def ensure_root(self) -> None:
        """Create the cache directory and its CACHEDIR.TAG."""
        self.root.mkdir(parents=True, exist_ok=True)
        tag = self.root / CACHEDIR_TAG
        if not tag.exists():
            tag.write_text(TAG_TEXT)

    # -- keys ----------------------------------------------------------------------------------
    @staticmethod
    def input_key(path: Path | str | ContentDir) -> str:
        """The key of an input artifact, read from its manifest (BadInput if it is none); of a
        plain file (a user's dataset file), ``sha256:`` + the hash of its bytes; of a
        :class:`ContentDir` (a user's dataset directory), ``sha256-tree:`` + that of its files."""
        if isinstance(path, ContentDir):
            if not path.path.is_dir():
                raise BadInput(f"{path.path}: no such directory")
            return tree_key(path.path)
        if Path(path).is_file():
            return file_key(Path(path))
        manifest = read_manifest(Path(path))
        if manifest is None:
            raise BadInput(f"{path} is not a craft artifact (no {MANIFEST}); "
                           "pass a directory that a craft stage produced")
        return str(manifest["key"])

    def input_keys(self, inputs: InputPaths) -> dict[str, str | list[str]]:
        keys: dict[str, str | list[str]] = {}
        for name, value in inputs.items():
            if isinstance(value, ContentDir):
                keys[name] = self.input_key(value)
            elif isinstance(value, (str, os.PathLike)):
                keys[name] = self.input_key(Path(value))
            else:
                keys[name] = [self.input_key(Path(v)) for v in value]
        return keys

    def _rel(self, path: Path) -> str:
        path = Path(path).absolute()
        try:
            return path.relative_to(self.root).as_posix()
        except ValueError:
            return str(path)

    # -- lookup --------------------------------------------------------------------------------
    def lookup(self, stage: str, key: str) -> Path | None:
        """The artifact directory of ``key`` if it is a valid artifact (cheap check) and the
        stage's whole output (not the logs a bundle kept of it), else None."""
        path = self.artifact_dir(stage, key)
        manifest = read_manifest(path)
        if manifest is None or manifest.get("key") != key or not is_whole(manifest):
            return None
        if cheap_check(path, manifest) is not None:
            return None
        return path

    def explain(self, stage: str, key: str, material: Mapping[str, Any],
                work_note: Callable[[Path], str] | None = None) -> str:
        """Why ``key`` is a miss, judged against the stage's existing artifacts.

        One of "no artifact", "config changed: a, b", "input changed", "code changed",
        "incomplete artifact" (a directory without a valid manifest), followed, when a work dir
        of this key exists, by ``work_note(work_dir)`` in parentheses (what a run will do with
        that partial work; default "partial work kept").
        """
        path = self.artifact_dir(stage, key)
        reason = "no artifact"
        if path.exists():
            reason = "incomplete or corrupt artifact"
        else:
            best: tuple[int, str] | None = None
            for entry in self.entries(stage):
                m = entry.manifest
                same_config = m.get("config") == material["config"]
                same_inputs = _manifest_input_keys(m) == material["inputs"]
                if same_config and same_inputs:
                    candidate = (0, "code changed")
                elif same_inputs:
                    changed = _changed_fields(m.get("config") or {}, material["config"])
                    candidate = (len(changed), "config changed: " + ", ".join(changed))
                elif same_config:
                    candidate = (100, "input changed")
                else:
                    continue
                if best is None or candidate[0] < best[0]:
                    best = candidate
            if best is not None:
                reason = best[1]
        work = self.work_dir(stage, key)
        if work.is_dir():
            reason += f" ({work_note(work) if work_note is not None else 'partial work kept'})"
        return reason

    # -- run -----------------------------------------------------------------------------------
    def run(self, stage: str, fn: StageFn, config: Any, inputs: InputPaths | None = None, *,
            progress: Callable[[int, int, str], None] | None = None,
            schema_version: int | str = 1, verify_inputs: bool = False,
            live_logs: Sequence[str] = (), resumes: bool = False, restart: bool = False,
            work_note: Callable[[Path], str] | None = None, reuse: Reuse | None = None,
            **runtime: Any) -> Outcome:
        """Run ``fn(config, inputs, out_dir, progress=..., **runtime)`` through the cache.

        A hit returns at once. On a miss, under the key's lock: the cache directory must be
        writable and every input must still match its manifest (sizes, no added file, the
        sha256 of files touched since; of every file with ``verify_inputs``), else BadInput
        before any work. The stage runs in the work dir; after it returns, temp files of killed
        writers are removed, its files hashed, the manifest written *into the work dir* and the
        work dir renamed into place: an artifact appears whole or not at all. Runtime keywords
        (``resume``, ``workers``) are not part of the key. A work dir left by an earlier run of
        the key is kept and said so (``work_note(work)``: what the stage does with it); a stage
        that ``resumes`` then gets ``resume=True``; ``restart`` discards it first. ``live_logs``
        are announced when the stage starts. ``reuse`` (the stage's) fills a new work dir from
        the finished artifacts of this stage built by the same code from the same inputs. A :class:`CraftError` from the stage
        passes through; any other exception, and a failed publication (a full disk), becomes
        :class:`StageFailed` naming what was kept. Either way nothing is published and the work
        dir stays, to resume from.
        """
        inputs = dict(inputs or {})
        input_keys = self.input_keys(inputs)
        material = key_material(stage, config, input_keys, schema_version)
        key = hashlib.sha256(canonical_json(material).encode()).hexdigest()
        found = self.lookup(stage, key)
        if found is not None:
            return Outcome(found, key, True, stage)

        check_writable(self.root)
        self.ensure_root()
        stage_dir = self.artifact_dir(stage, key).parent
        if stage_dir.is_symlink() or (stage_dir.exists() and not inside(stage_dir, self.root)):
            # verify would flag every artifact published through it ("leads out of the cache")
            raise BadInput(f"{stage_dir}: a link (to {os.path.realpath(stage_dir)}), not a "
                           "directory of the cache; the cache keeps each stage's artifacts in "
                           "a directory of its own: replace the link with one (move its "
                           "contents in) or point --cache-dir at the other place")
        short = f"{stage}/{key[:KEY_PREFIX_LEN]}"
        with file_lock(self.lock_path(key),
                       on_wait=lambda: self.log(f"{short}: waiting for another run of this key")):
            found = self.lookup(stage, key)
            if found is not None:
                return Outcome(found, key, True, stage)
            self.check_inputs(inputs, verify=verify_inputs, keys=input_keys)
            work = self.work_dir(stage, key)
            if restart and work.exists():
                _remove(work)
                self.log(f"  {short}: its partial work discarded (--restart)")
            if work.is_dir():  # a killed or interrupted run's
                if resumes:
                    runtime = {**runtime, "resume": True}
                self.log(f"  {short}: {work_note(work) if work_note else 'partial work kept'}")
            work.mkdir(parents=True, exist_ok=True)
            if not inside(work, self.root):  # it is hashed and renamed into the cache
                raise BadInput(f"work dir {work} leads out of the cache {self.root} (a symlinked "
                               ".work?); make .work a directory of the cache")
            if reuse is not None:
                donors = [(e.path, e.config) for e in self.entries(stage)
                          if all(e.manifest.get(k) == material[k] for k in
                                 ("source_digest", "package_version", "schema_version"))
                          and _manifest_input_keys(e.manifest) == material["inputs"]]
                reused = reuse(config, work, donors) if donors else ""
                if reused:
                    self.log(f"  {short}: reuses {reused}")
            live = list(live_logs)
            if live:  # a log a person can watch while the stage runs (flushed per record)
                self.log(f"  logging {short}: {', '.join(str(work / n) for n in live)}")
            start, t0, cpu0 = timestamp_now(), time.perf_counter(), cpu_seconds()
            call_inputs = {name: (Path(v) if isinstance(v, (str, os.PathLike))
                                  else [Path(p) for p in v]) for name, v in inputs.items()}
            try:
                fn(config, call_inputs, work, progress=progress, **runtime)
            except CraftError:
                raise
            except Exception as exc:
                raise StageFailed(failure_message(stage, exc, work)) from exc
            wall_s, cpu_s = time.perf_counter() - t0, cpu_seconds() - cpu0
            try:
                for debris in temp_debris(work):  # a writer killed mid-file left it
                    _remove(debris)
                files = hash_tree(work)
                end = timestamp_now()
                self._write_manifest(work, {
                    "format": MANIFEST_FORMAT,
                    "key": key,
                    "stage": stage,
                    "schema_version": schema_version,
                    "config": material["config"],
                    "inputs": self._manifest_inputs(inputs, input_keys),
                    "package_version": material["package_version"],
                    "source_digest": material["source_digest"],
                    "files": files,
                    "total_bytes": sum(f["size"] for f in files.values()),
                    "timings": {"start": start, "end": end, "wall_s": round(wall_s, 6),
                                "cpu_s": round(cpu_s, 3)},
                    "created": end,
                })
                final = self._publish(stage, key, work)
            except (OSError, ValueError) as exc:
                raise StageFailed(failure_message(stage, exc, work, "could not be published"))\
                    from exc
        return Outcome(final, key, False, stage)

    def check_inputs(self, inputs: InputPaths, verify: bool = False,
                     keys: Mapping[str, str | list[str]] | None = None) -> None:
        """BadInput if an input artifact no longer matches its manifest (:mod:`cache_checks`),
        or a plain file (or :class:`ContentDir`) input no longer has the content it was keyed
        by (``keys``: as :meth:`input_keys` computed them; a file re-hashed if touched since,
        always with ``verify``)."""
        for name, value in inputs.items():
            paths = [value] if isinstance(value, (str, os.PathLike)) else list(value)
            given = (keys or {}).get(name)
            unkeyed: list[str | None] = [None] * len(paths)
            keyed: list[str | None] = ([given] if isinstance(given, str)
                                       else list(given) if given else unkeyed)
            for path, key in zip(paths, keyed):
                if isinstance(path, ContentDir):
                    now = tree_key(path.path, rehash=verify) if path.path.is_dir() else None
                    if key is not None and now != key:
                        raise BadInput(f"input {name} ({path.path}) changed while craft was "
                                       "keying it; run the command again")
                    continue
                if Path(path).is_file():
                    now = file_key(Path(path), rehash=verify)
                    if key is not None and now != key:
                        raise BadInput(f"input {name} ({path}) changed while craft was keying "
                                       "it; run the command again")
                    continue
                manifest = read_manifest(Path(path))
                if manifest is None:
                    raise BadInput(f"input {name}: {path} is not a craft artifact (no {MANIFEST})")
                refuse_changed_input(name, Path(path), manifest, verify)

    def _manifest_inputs(self, inputs: InputPaths, keys: Mapping[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, value in inputs.items():
            if isinstance(value, (str, os.PathLike)):
                out[name] = {"key": keys[name], "path": self._rel(Path(value))}
            else:
                out[name] = [{"key": k, "path": self._rel(Path(p))} for k, p in zip(keys[name], value)]
        return out

    def install(self, stage: str, key: str, directory: Path) -> bool:
        """Move ``directory`` (of this cache's root, its manifest written) into place as the
        artifact of ``key``, what :mod:`craft_cli.cache.bundle` unpacks, unless the cache has
        one there (a run may have built it meanwhile): whether it was moved."""
        if not inside(directory, self.root):
            raise BadInput(f"{directory}: not in the cache {self.root}")
        with file_lock(self.lock_path(key)):
            if read_manifest(self.artifact_dir(stage, key)) is not None:
                return False
            self._publish(stage, key, directory)
            return True

    def _publish(self, stage: str, key: str, work: Path) -> Path:
        final = self.artifact_dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():  # a stale directory without a valid manifest: move it out of the way
            other = read_manifest(final)
            if other is not None and other.get("key") != key and cheap_check(final, other) is None:
                raise StageFailed(f"key prefix collision at {final}: {other.get('key')} vs {key}")
            self._discard(final)
        os.replace(work, final)
        return final

    def _write_manifest(self, directory: Path, manifest: Mapping[str, Any]) -> None:
        write_json_atomic(directory / MANIFEST, manifest)

    def _discard(self, path: Path) -> None:
        if path.is_symlink() or not inside(path, self.root):
            raise StageFailed(f"{path} leads out of the cache {self.root}; not removing it")
        trash = self.root / ".trash" / f"{path.name}-{uuid.uuid4().hex[:8]}"
        trash.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, trash)
        shutil.rmtree(trash, ignore_errors=True)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _manifest_input_keys(manifest: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in (manifest.get("inputs") or {}).items():
        out[name] = value["key"] if isinstance(value, dict) else [v["key"] for v in value]
    return out


def _changed_fields(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
