"""What the stage cache holds and its upkeep: listing (``entries``, ``find`` by key prefix),
``verify`` (re-hash, quarantine) and ``gc`` (remove what is not a valid artifact), mixed into
:class:`craft_cli.cache.store.Cache`.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from craft_cli.cache.files import (
    CACHEDIR_TAG,
    KEY_PREFIX_LEN,
    MANIFEST,
    cheap_check,
    dir_size,
    inside,
    is_temp,
    is_whole,
    manifest_bytes,
    read_manifest,
    safe_member,
    sha256_file,
    temp_debris,
    total_problem,
    try_lock,
    walk_files,
)
from stages.common.errors import BadInput, StageFailed


@dataclasses.dataclass(frozen=True)
class Problem:
    """A cache entry that failed ``verify``: where it was, what is wrong, where it went."""

    stage: str
    key: str
    path: Path
    message: str
    moved_to: Path | None = None
    kept_because: str | None = None  # why it was not set aside (a read-only cache, ...)

    @property
    def entry(self) -> str:
        return f"{self.stage}/{self.key[:KEY_PREFIX_LEN]}" if self.key else str(self.path)


@dataclasses.dataclass(frozen=True)
class Entry:
    """One artifact of the cache, as listed by ``craft cache ls``."""

    stage: str
    key: str
    path: Path
    config: dict[str, Any]
    size: int
    created: str
    wall_s: float | None
    manifest: dict[str, Any]


class CacheMaintenance:
    """The cache root's layout (stage dirs, locks, the tag), ``verify`` and ``gc``: the base of
    :class:`craft_cli.cache.store.Cache`."""

    root: Path

    log: Callable[[str], None]

    def stage_dirs(self) -> list[Path]:
        if not self.root.is_dir():
            return []
        return sorted(p for p in self.root.iterdir() if p.is_dir() and not p.name.startswith("."))

    def lock_path(self, key: str) -> Path:
        return self.root / ".locks" / f"{key}.lock"

    def is_cache(self) -> bool:
        return (self.root / CACHEDIR_TAG).is_file()

    def verify(self, quarantine: bool = True,
               progress: Callable[[int, int, str], None] | None = None) -> tuple[int, list[Problem]]:
        """Re-hash every file of every artifact; return (artifacts checked, problems).

        Each corrupt entry is moved to ``<cache>/.corrupt/`` (``quarantine``), so it is never
        used as a hit and the next run rebuilds it. A stage directory without a valid manifest
        is not an artifact and is left to ``gc``. Nothing outside the cache root is hashed: an
        entry that leads out of it (a symlink) is a problem, left where it is. BadInput when
        the root is not a craft cache (missing, a file, no CACHEDIR.TAG).
        """
        self._require_cache("verify")
        problems: list[Problem] = []
        candidates: list[tuple[Path, Path]] = []
        for stage_dir in self.stage_dirs():
            if not inside(stage_dir, self.root) or stage_dir.is_symlink():
                problems.append(Problem(stage_dir.name, "", stage_dir, _outside(stage_dir)))
                continue
            for p in sorted(stage_dir.iterdir()):
                if p.is_symlink() or not inside(p, self.root):
                    problems.append(Problem(stage_dir.name, "", p, _outside(p)))
                elif (p / MANIFEST).exists():
                    candidates.append((stage_dir, p))
        for i, (stage_dir, path) in enumerate(candidates):
            if progress is not None:
                progress(i, len(candidates), f"verify {stage_dir.name}/{path.name}")
            manifest = read_manifest(path)
            if manifest is None:
                problems.append(Problem(stage_dir.name, "", path, "unreadable manifest.json"))
                continue
            message = verify_files(path, manifest)
            if message is not None:
                problems.append(Problem(str(manifest.get("stage", stage_dir.name)),
                                        str(manifest["key"]), path, message))
        if progress is not None:
            progress(len(candidates), len(candidates), "verify")
        if quarantine:
            problems = [self._set_aside(p) if not p.message.startswith(_OUTSIDE) else p
                        for p in problems]
        return len(candidates), problems

    def _require_cache(self, what: str) -> None:
        if not self.root.exists():
            raise BadInput(f"{what}: no cache at {self.root} (pass --cache-dir or set CRAFT_CACHE_DIR)")
        if not self.root.is_dir():
            raise BadInput(f"{what}: {self.root} is a file, not a cache directory")
        if not self.is_cache():
            raise BadInput(f"{self.root} is not a craft cache (no {CACHEDIR_TAG}); refusing to {what}")

    def _set_aside(self, p: Problem) -> Problem:
        """``p`` moved to .corrupt/, or, where it cannot be moved (a read-only cache), named
        with the reason: every corrupt entry is reported either way."""
        try:
            return dataclasses.replace(p, moved_to=self._quarantine(p.path))
        except OSError as e:
            return dataclasses.replace(p, kept_because=e.strerror or str(e))

    def _quarantine(self, path: Path) -> Path:
        dest = self.root / ".corrupt" / f"{path.parent.name}-{path.name}-{uuid.uuid4().hex[:6]}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, dest)
        return dest

    def gc(self, dry_run: bool = False) -> list[tuple[Path, int, str]]:
        """Remove work dirs, quarantined and stale entries: everything that is not a valid artifact.

        Returns ``(path, bytes, why)`` for each thing removed (or that would be, with
        ``dry_run``). Work dirs of a key whose lock is held by a running stage are kept, and so
        is anything that leads out of the cache root (a symlinked ``.work``, ``.corrupt`` or
        stage directory: its target is never entered; ``self.log`` names it). Refuses a
        directory that is not a craft cache (BadInput); StageFailed naming the first failure
        when something could not be removed (a read-only cache), after removing the rest.
        """
        self._require_cache("gc")
        doomed: list[tuple[Path, int, str]] = []
        held: list[int] = []
        failed: list[tuple[Path, str]] = []
        try:
            for work in self._members(self.root / ".work"):
                key = work.name.rpartition("-")[2]
                fd = try_lock(self.lock_path(key)) if self.lock_path(key).exists() else -1
                if fd is None:
                    continue  # a run of this key is in progress
                if fd >= 0:
                    held.append(fd)
                doomed.append((work, dir_size(work), "work dir"))
            for name, why in ((".corrupt", "failed verify"), (".trash", "trash")):
                doomed += [(p, dir_size(p), why) for p in self._members(self.root / name)]
            doomed += [(p, _size(p), "temp file") for p in sorted(self.root.iterdir())
                       if is_temp(p.name) and p.is_file() and not p.is_symlink()]
            for stage_dir in self.stage_dirs():
                for path in self._members(stage_dir):
                    manifest = read_manifest(path) if path.is_dir() else None
                    if manifest is None:
                        doomed.append((path, _size(path), "not an artifact (no manifest)"))
                    elif (problem := cheap_check(path, manifest)) is not None:
                        doomed.append((path, dir_size(path), f"incomplete artifact ({problem})"))
                    else:
                        doomed += [(t, _size(t), "temp file") for t in temp_debris(path)]
            if not dry_run:
                for path, _, _ in doomed:
                    # an entry its directory will not let go of is not emptied either
                    error = _remove(path) if os.access(path.parent, os.W_OK) else \
                        f"read-only: {path.parent} is not writable"
                    if error is not None:
                        failed.append((path, error))
        finally:
            for fd in held:
                os.close(fd)
        if not dry_run:
            self._gc_locks()
        if failed:
            removed = [d for d in doomed if d[0] not in {p for p, _ in failed}]
            path, error = failed[0]
            raise StageFailed(
                f"gc could not remove {len(failed)} of {len(doomed)} item(s): {path}: {error}; "
                f"removed {len(removed)} ({sum(size for _, size, _ in removed)} bytes), "
                "the rest is kept")
        return doomed

    def _members(self, directory: Path) -> list[Path]:
        """The entries of a cache directory that lie inside the cache root; each one that leads
        out of it (or the directory itself, if it does) is logged and left alone."""
        if not directory.is_dir():
            return []
        if directory != self.root and (directory.is_symlink() or not inside(directory, self.root)):
            self.log(f"kept {directory}: {_outside(directory)}")
            return []
        out = []
        for p in sorted(directory.iterdir()):
            if p.is_symlink() or not inside(p, self.root):
                self.log(f"kept {p}: {_outside(p)}")
            else:
                out.append(p)
        return out

    def _gc_locks(self) -> None:
        """Unlink lock files that nobody holds and whose key has no work dir."""
        working = {p.name.rpartition("-")[2] for p in (self.root / ".work").glob("*")}
        for lock in self._members(self.root / ".locks"):
            if lock.suffix != ".lock" or lock.stem in working:
                continue
            fd = try_lock(lock)
            if fd is None:
                continue
            try:
                lock.unlink(missing_ok=True)
            except OSError:
                pass  # a read-only cache: gc() has said so already
            finally:
                os.close(fd)

    # -- listing ---------------------------------------------------------------------------------
    def entries(self, stage: str | None = None) -> list[Entry]:
        """Every directory with a manifest, oldest first (no hashing)."""
        out = []
        for stage_dir in self.stage_dirs():
            if stage is not None and stage_dir.name != stage:
                continue
            for path in sorted(p for p in stage_dir.iterdir() if p.is_dir()):
                manifest = read_manifest(path)
                if manifest is None:
                    continue
                timings = manifest.get("timings") or {}
                out.append(Entry(
                    stage=str(manifest.get("stage", stage_dir.name)),
                    key=str(manifest["key"]),
                    path=path,
                    config=manifest.get("config") or {},
                    size=manifest_bytes(manifest),
                    created=str(manifest.get("created", "")),
                    wall_s=timings.get("wall_s"),
                    manifest=manifest,
                ))
        return sorted(out, key=lambda e: (e.created, e.stage, e.key))

    def find(self, prefix: str, stage: str | None = None) -> Path | None:
        """The one artifact (of ``stage``, if given) whose key starts with ``prefix`` (>= 4 hex)."""
        prefix = prefix.lower()
        if len(prefix) < 4 or any(c not in "0123456789abcdef" for c in prefix):
            return None
        hits = [e.path for e in self.entries(stage)
                if e.key.startswith(prefix) and is_whole(e.manifest)]
        if len(hits) > 1:
            raise BadInput(f"key prefix {prefix!r} is ambiguous: {', '.join(map(str, hits))}")
        return hits[0] if hits else None



_OUTSIDE = "leads out of the cache"


def _outside(path: Path) -> str:
    return f"{_OUTSIDE} (to {os.path.realpath(path)}); not touched"


def _size(path: Path) -> int:
    try:
        return dir_size(path) if path.is_dir() else path.stat().st_size
    except OSError:
        return 0


def _remove(path: Path) -> str | None:
    """Remove a file or a directory tree (never following a symlink); the first error, or None."""
    errors: list[str] = []

    def record(_fn, where, exc_info) -> None:
        exc = exc_info[1]
        errors.append(f"{getattr(exc, 'strerror', None) or exc} ({where})")

    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, onerror=record)
        else:
            path.unlink(missing_ok=True)
    except OSError as exc:
        errors.append(exc.strerror or str(exc))
    return errors[0] if errors else None


def verify_files(path: Path, manifest: Mapping[str, Any]) -> str | None:
    files = manifest.get("files")
    if not isinstance(files, dict):
        return "manifest lists no files"
    for rel, meta in sorted(files.items()):
        target = safe_member(path, rel)
        if target is None or not isinstance(meta, dict):
            return f"{rel}: manifest entry outside the artifact; not hashed"
        if not target.is_file():
            return f"{rel}: missing"
        digest = sha256_file(target)
        if digest != meta.get("sha256"):
            return f"{rel}: sha256 {digest[:12]} != manifest {str(meta.get('sha256'))[:12]}"
    extra = sorted({p.relative_to(path).as_posix() for p in walk_files(path)} - set(files))
    if extra:
        return f"{extra[0]}: not in the manifest" + (f" (and {len(extra) - 1} more)" if len(extra) > 1 else "")
    return total_problem(manifest)
