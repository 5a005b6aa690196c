"""Maintenance of the stage cache: ``verify`` (re-hash, quarantine) and ``gc`` (remove what is
not a valid artifact), mixed into :class:`craft_cli.cache.Cache`.

:class:`Problem` is re-exported by :mod:`craft_cli.cache`; import it from there.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from craft_cli.cache_files import (
    CACHEDIR_TAG,
    KEY_PREFIX_LEN,
    MANIFEST,
    _cheap_check,
    _try_lock,
    _walk_files,
    dir_size,
    read_manifest,
    sha256_file,
)
from stages.errors import BadInput


@dataclasses.dataclass(frozen=True)
class Problem:
    """A cache entry that failed ``verify``: where it was, what is wrong, where it went."""

    stage: str
    key: str
    path: Path
    message: str
    moved_to: Path | None = None

    @property
    def entry(self) -> str:
        return f"{self.stage}/{self.key[:KEY_PREFIX_LEN]}" if self.key else str(self.path)


class CacheMaintenance:
    """``verify`` and ``gc`` of :class:`craft_cli.cache.Cache` (which provides the paths)."""

    root: Path

    if TYPE_CHECKING:
        def stage_dirs(self) -> list[Path]: ...
        def lock_path(self, key: str) -> Path: ...
        def is_cache(self) -> bool: ...

    def verify(self, quarantine: bool = True,
               progress: Callable[[int, int, str], None] | None = None) -> tuple[int, list[Problem]]:
        """Re-hash every file of every artifact; return (artifacts checked, problems).

        Each corrupt entry is moved to ``<cache>/.corrupt/`` (``quarantine``), so it is never
        used as a hit and the next run rebuilds it. A stage directory without a valid manifest
        is not an artifact and is left to ``gc``.
        """
        problems: list[Problem] = []
        candidates = [(stage_dir, p) for stage_dir in self.stage_dirs()
                      for p in sorted(stage_dir.iterdir()) if (p / MANIFEST).exists()]
        for i, (stage_dir, path) in enumerate(candidates):
            if progress is not None:
                progress(i, len(candidates), f"verify {stage_dir.name}/{path.name}")
            manifest = read_manifest(path)
            if manifest is None:
                problems.append(Problem(stage_dir.name, "", path, "unreadable manifest.json"))
                continue
            message = _verify_files(path, manifest)
            if message is not None:
                problems.append(Problem(str(manifest.get("stage", stage_dir.name)),
                                        str(manifest["key"]), path, message))
        if progress is not None:
            progress(len(candidates), len(candidates), "verify")
        if quarantine:
            problems = [dataclasses.replace(p, moved_to=self._quarantine(p.path)) for p in problems]
        return len(candidates), problems

    def _quarantine(self, path: Path) -> Path:
        dest = self.root / ".corrupt" / f"{path.parent.name}-{path.name}-{uuid.uuid4().hex[:6]}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(path, dest)
        return dest

    def gc(self, dry_run: bool = False) -> list[tuple[Path, int, str]]:
        """Remove work dirs, quarantined and stale entries: everything that is not a valid artifact.

        Returns ``(path, bytes, why)`` for each thing removed (or that would be, with
        ``dry_run``). Work dirs of a key whose lock is held by a running stage are kept.
        Refuses to touch a directory that has no CACHEDIR.TAG.
        """
        if not self.root.exists():
            return []
        if not self.is_cache():
            raise BadInput(f"{self.root} is not a craft cache (no {CACHEDIR_TAG}); refusing to gc")
        doomed: list[tuple[Path, int, str]] = []
        held: list[int] = []
        try:
            work_root = self.root / ".work"
            for work in sorted(work_root.iterdir()) if work_root.is_dir() else []:
                key = work.name.rpartition("-")[2]
                fd = _try_lock(self.lock_path(key)) if self.lock_path(key).exists() else -1
                if fd is None:
                    continue  # a run of this key is in progress
                if fd >= 0:
                    held.append(fd)
                doomed.append((work, dir_size(work), "work dir"))
            for name, why in ((".corrupt", "failed verify"), (".trash", "trash")):
                for path in sorted((self.root / name).iterdir()) if (self.root / name).is_dir() else []:
                    doomed.append((path, dir_size(path), why))
            for stage_dir in self.stage_dirs():
                for path in sorted(stage_dir.iterdir()):
                    manifest = read_manifest(path) if path.is_dir() else None
                    if manifest is None:
                        doomed.append((path, dir_size(path) if path.is_dir() else path.stat().st_size,
                                       "not an artifact (no manifest)"))
                    elif (problem := _cheap_check(path, manifest)) is not None:
                        doomed.append((path, dir_size(path), f"incomplete artifact ({problem})"))
                    else:
                        for tmp in path.glob(f".{MANIFEST}.*.tmp"):
                            doomed.append((tmp, tmp.stat().st_size, "temp file"))
            if not dry_run:
                for path, _, _ in doomed:
                    if path.is_dir() and not path.is_symlink():
                        shutil.rmtree(path, ignore_errors=True)
                    else:
                        path.unlink(missing_ok=True)
        finally:
            for fd in held:
                os.close(fd)
        if not dry_run:
            self._gc_locks()
        return doomed

    def _gc_locks(self) -> None:
        """Unlink lock files that nobody holds and whose key has no work dir."""
        lock_root = self.root / ".locks"
        working = {p.name.rpartition("-")[2] for p in (self.root / ".work").glob("*")}
        for lock in lock_root.glob("*.lock") if lock_root.is_dir() else []:
            if lock.stem in working:
                continue
            fd = _try_lock(lock)
            if fd is None:
                continue
            try:
                lock.unlink(missing_ok=True)
            finally:
                os.close(fd)


def _verify_files(path: Path, manifest: Mapping[str, Any]) -> str | None:
    files = manifest.get("files")
    if not isinstance(files, dict):
        return "manifest lists no files"
    for rel, meta in sorted(files.items()):
        target = path / rel
        if not target.is_file():
            return f"{rel}: missing"
        digest = sha256_file(target)
        if digest != meta.get("sha256"):
            return f"{rel}: sha256 {digest[:12]} != manifest {str(meta.get('sha256'))[:12]}"
    extra = sorted({p.relative_to(path).as_posix() for p in _walk_files(path)} - set(files))
    if extra:
        return f"{extra[0]}: not in the manifest" + (f" (and {len(extra) - 1} more)" if len(extra) > 1 else "")
    return None
