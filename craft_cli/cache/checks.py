"""What the stage cache checks around a stage run, so that nothing is lost and nothing is
silently wrong:

- before: the cache directory is a writable directory (:func:`check_writable`: bad input,
  exit 2, before any work), and every input artifact still is what its manifest says
  (:func:`input_problem`: every listed file there with its size, no file added, and the sha256
  of every file whose mtime moved since it was hashed, or of every file with ``verify``);
- after a failure: one line naming what failed, where, and what was kept
  (:func:`failure_message`).

Everything here is used by :class:`craft_cli.cache.store.Cache`.
"""

from __future__ import annotations

import errno
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from craft_cli.cache.files import (
    KEY_PREFIX_LEN,
    MANIFEST,
    is_temp,
    safe_member,
    sha256_file,
    walk_files,
)
from stages.common.errors import BadInput, StageFailed
from stages.common.files import temp_name

# errors of a full disk or a read-only file system, wherever they come from
DISK_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS}
_DISK_TEXT = {errno.ENOSPC: "disk full", errno.EFBIG: "file too large (disk limit)",
              errno.EDQUOT: "disk quota exceeded", errno.EROFS: "read-only file system"}


# --------------------------------------------------------------------------------------------
# the cache directory


def check_writable(root: Path) -> None:
    """BadInput unless ``root`` is (or can be made) a directory this process can write."""
    if root.exists() and not root.is_dir():
        raise BadInput(f"cache directory {root} is a file, not a directory; "
                       "pass a directory as --cache-dir (or CRAFT_CACHE_DIR)")
    try:
        root.mkdir(parents=True, exist_ok=True)
        probe = temp_name(root / "write-probe")
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.close(fd)
        probe.unlink()
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise StageFailed(f"cache directory {root}: {_DISK_TEXT[exc.errno]}; "
                              "nothing was run") from None
        raise BadInput(f"cache directory {root} is not writable ({exc.strerror or exc}); "
                       "pass a writable --cache-dir (or CRAFT_CACHE_DIR)") from None


# --------------------------------------------------------------------------------------------
# inputs


def input_problem(artifact: Path, manifest: Mapping[str, Any], verify: bool = False) -> str | None:
    """None when ``artifact`` still holds exactly the files its manifest lists, else what differs.

    Sizes are always compared and files not in the manifest are refused; a file is re-hashed
    when its mtime differs from the one recorded at publication (manifests without it: when it
    is newer than the manifest), and every file is with ``verify``.
    """
    files = manifest.get("files")
    if not isinstance(files, dict):
        return "its manifest lists no files"
    try:
        manifest_mtime = (artifact / MANIFEST).stat().st_mtime_ns
    except OSError:
        return f"{MANIFEST}: missing"
    for rel, meta in sorted(files.items()):
        target = safe_member(artifact, rel)
        if target is None or not isinstance(meta, dict):
            return f"{rel}: manifest entry outside the artifact"
        try:
            st = target.stat()
        except OSError:
            return f"{rel}: missing"
        if st.st_size != meta.get("size"):
            return f"{rel}: {st.st_size} bytes, the manifest says {meta.get('size')}"
        recorded = meta.get("mtime_ns")
        moved = st.st_mtime_ns != recorded if isinstance(recorded, int) \
            else st.st_mtime_ns > manifest_mtime
        if (verify or moved) and sha256_file(target) != meta.get("sha256"):
            return f"{rel}: content changed (sha256 differs from the manifest)"
    extra = sorted({p.relative_to(artifact).as_posix() for p in walk_files(artifact)} - set(files))
    if extra:
        more = f" (and {len(extra) - 1} more)" if len(extra) > 1 else ""
        return f"{extra[0]}: not in the manifest{more}"
    return None


def refuse_changed_input(name: str, artifact: Path, manifest: Mapping[str, Any],
                         verify: bool = False) -> None:
    """BadInput naming the input and what changed, if :func:`input_problem` finds anything."""
    problem = input_problem(artifact, manifest, verify)
    if problem is not None:
        entry = f"{manifest.get('stage', artifact.parent.name)}/{str(manifest['key'])[:KEY_PREFIX_LEN]}"
        raise BadInput(f"input {name} ({entry}, {artifact}) changed after it was cached: "
                       f"{problem}; run `craft cache verify` (it sets the artifact aside and "
                       "the next run rebuilds it)")


# --------------------------------------------------------------------------------------------
# failures


def disk_errno(exc: BaseException) -> int | None:
    """The errno of a full disk or read-only file system behind ``exc`` (an OSError, or a
    library's error that quotes it as "os error N", as safetensors does), else None."""
    if isinstance(exc, OSError):
        return exc.errno if exc.errno in DISK_ERRNOS else None
    found = re.search(r"os error (\d+)", str(exc))
    return int(found.group(1)) if found and int(found.group(1)) in DISK_ERRNOS else None


def kept_files(work: Path) -> int:
    """Finished files in a work dir (temp files of interrupted writers not counted)."""
    try:
        return sum(1 for p in walk_files(work) if not any(is_temp(q) for q in p.parts))
    except OSError:
        return 0


def failure_message(stage: str, exc: BaseException, work: Path, what: str = "failed") -> str:
    """One line: what failed (for a full disk or a read-only cache: where), and what was kept."""
    kept = kept_files(work)
    keep = f"partial work kept in {work}: {kept} file(s)" if kept else f"work dir {work} kept"
    code = disk_errno(exc)
    if code is not None:
        where = getattr(exc, "filename", None) or work
        text = f"stage {stage} {what}: {_DISK_TEXT[code]} writing {where}"
    else:
        text = f"stage {stage} {what}: {type(exc).__name__}: {exc}"
    return " ".join(f"{text} ({keep})".split())
