"""Files and locks of the stage cache: constants of the layout, hashing, manifest and summary I/O,
the cheap "every file is there with its size" check and the fcntl locks.

Everything here is re-exported by :mod:`craft_cli.cache.store`; import it from there.
"""

from __future__ import annotations

import datetime as dt
import errno
import fcntl
import hashlib
import json
import os
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from craft_cli.cache.keys import json_default
from stages.common import files as common_files

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "craft-manifest/1"
SUMMARY = "summary.json"
KEY_PREFIX_LEN = 16  # hex characters of the key in an artifact's directory name
CACHEDIR_TAG = "CACHEDIR.TAG"
TAG_TEXT = (
    "Signature: 8a477f597d28d172789f06886806bc55\n"
    "# This file is a cache directory tag created by craft (the stage cache).\n"
    "# For information about cache directory tags, see https://bford.info/cachedir/\n"
)
CHUNK_BYTES = 1 << 20  # [bytes] read size when hashing


# --------------------------------------------------------------------------------------------
# files


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK_BYTES):
            h.update(chunk)
    return h.hexdigest()


FILE_KEY_PREFIX = "sha256:"  # the key of a plain file input: "sha256:<hex of its bytes>"
_file_keys: dict[tuple[str, int, int, int], str] = {}


def file_key(path: Path, rehash: bool = False) -> str:
    """The key of a plain file given as a stage input (a user's dataset file, not an artifact):
    ``sha256:`` + the sha256 of its bytes, so a changed file is another input. Hashed once per
    process while the file's size, mtime and inode stay (``rehash``: hash it again anyway)."""
    st = path.stat()
    stamp = (str(path.absolute()), st.st_size, st.st_mtime_ns, st.st_ino)
    if rehash or stamp not in _file_keys:
        _file_keys[stamp] = FILE_KEY_PREFIX + sha256_file(path)
    return _file_keys[stamp]


TREE_KEY_PREFIX = "sha256-tree:"  # the key of a directory input keyed by its content


@dataclass(frozen=True)
class ContentDir(os.PathLike):
    """A directory given as a stage input that is keyed by its content (a user's dataset
    directory, ``craft convert --from lerobot DIR``), not by a manifest: it is no artifact.
    The stage receives a plain :class:`Path`."""

    path: Path

    def __fspath__(self) -> str:
        return os.fspath(self.path)


def content_files(root: Path) -> list[tuple[str, Path]]:
    """(relative posix path, path) of every file under ``root``, sorted by relative path:
    symlinks followed (a Hugging Face snapshot is links into its blob store; a link seen twice
    counts once), hidden entries skipped (``.git``, ``.cache/huggingface``: not the data)."""
    out: list[tuple[str, Path]] = []
    seen: set[str] = set()
    for here, dirs, files in os.walk(root, followlinks=True):
        real = os.path.realpath(here)
        if real in seen:  # a link back up the tree
            dirs[:] = []
            continue
        seen.add(real)
        dirs[:] = [d for d in dirs if not d.startswith(".")]
        for name in files:
            p = Path(here) / name
            if not name.startswith(".") and p.is_file():
                out.append((p.relative_to(root).as_posix(), p))
    return sorted(out)


def tree_key(root: Path, rehash: bool = False) -> str:
    """The key of a directory given as an input (:class:`ContentDir`): ``sha256-tree:`` + the
    sha256 over every file's relative path and :func:`file_key` (its bytes), in
    :func:`content_files` order, so that a changed, added, removed or renamed file is another
    input. Each file is hashed once per process while it stays (``rehash``: again anyway)."""
    h = hashlib.sha256()
    for rel, path in content_files(root):
        h.update(f"{rel}\0{file_key(path, rehash)}\n".encode())
    return TREE_KEY_PREFIX + h.hexdigest()


def is_temp(name: str) -> bool:
    """Whether a file or directory name is a writer's temporary name (every writer in craft
    names its temporary by :func:`stages.common.files.temp_name`): debris of a writer that was
    killed, never part of an artifact."""
    return common_files.is_temp_name(name)


def walk_files(root: Path) -> list[Path]:
    """Every file under ``root`` except the manifest, sorted by relative path; symlinks are
    listed (as files) but never followed into directories."""
    files = [p for p in root.rglob("*") if (p.is_symlink() or p.is_file())
             and p.relative_to(root).as_posix() != MANIFEST]
    return sorted(files, key=lambda p: p.relative_to(root).as_posix())


def temp_debris(root: Path) -> list[Path]:
    """The temp files and directories under ``root`` (outermost only), sorted."""
    found: list[Path] = []
    for p in sorted(root.rglob("*")):
        if is_temp(p.name) and not any(q in p.parents for q in found):
            found.append(p)
    return found


def hash_tree(root: Path) -> dict[str, dict[str, Any]]:
    """``{relative posix path: {"sha256": hex, "size": bytes, "mtime_ns": int}}`` for every
    regular file under ``root``. A symlink in ``root`` is refused (``ValueError``): an artifact
    holds its own bytes."""
    out = {}
    for p in walk_files(root):
        rel = p.relative_to(root).as_posix()
        if p.is_symlink():
            raise ValueError(f"{rel} is a symlink; an artifact holds only regular files")
        st = p.stat()
        out[rel] = {"sha256": sha256_file(p), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    return out


# --------------------------------------------------------------------------------------------
# containment: nothing outside the cache is deleted or hashed


def inside(path: Path, root: Path) -> bool:
    """Whether ``path``, with every symlink resolved, lies in (or is) ``root`` resolved."""
    try:
        resolved = Path(os.path.realpath(path))
        base = Path(os.path.realpath(root))
    except (OSError, ValueError):
        return False
    return resolved == base or base in resolved.parents


def safe_member(artifact: Path, rel: Any) -> Path | None:
    """``artifact / rel`` for a manifest entry that is a relative, normalised posix path inside
    the artifact (no ``..``, no ``.``, not absolute, no symlink out of it); None otherwise."""
    if not isinstance(rel, str) or not rel or rel.startswith("/") or "\\" in rel or "\0" in rel:
        return None
    parts = rel.split("/")
    if any(part in ("", ".", "..") for part in parts):
        return None
    target = artifact.joinpath(*parts)
    if not inside(target, artifact) or target.is_symlink():
        return None
    return target


def write_json_atomic(path: Path, obj: Any) -> None:
    """``obj`` as JSON at ``path``, atomically (:func:`stages.common.files.write_json_atomic`;
    paths and the like as :func:`json_default` writes them)."""
    common_files.write_json_atomic(path, obj, default=json_default)


def read_manifest(artifact: Path) -> dict[str, Any] | None:
    """The parsed manifest of an artifact directory, or None when it has none (not an artifact)."""
    try:
        with open(Path(artifact) / MANIFEST, encoding="utf-8") as f:
            manifest = json.load(f)
    except (FileNotFoundError, NotADirectoryError):
        return None
    except (OSError, ValueError):
        return None
    return manifest if isinstance(manifest, dict) and "key" in manifest else None


def without(manifest: Mapping[str, Any], kept: Callable[[str], bool],
            partial: bool = False) -> dict[str, Any]:
    """``manifest`` listing only the files ``kept`` keeps: the others, with what an earlier
    copy left out, under ``left_out`` ({path: size}), the total recounted, so the copy still
    checks whole and says what it lacks (a slim policy export, a bundle's artifact).
    ``partial``: what is kept is no longer the stage's output (:func:`is_whole`)."""
    files = manifest.get("files") or {}
    left_out = dict(manifest.get("left_out") or {})
    left_out.update({rel: meta.get("size") for rel, meta in files.items() if not kept(rel)})
    out: dict[str, Any] = {**manifest, "files": {r: m for r, m in files.items() if kept(r)},
                           "left_out": dict(sorted(left_out.items()))}
    if "total_bytes" in manifest:
        out["total_bytes"] = sum(int(m["size"]) for m in out["files"].values())
    if partial or manifest.get("partial"):
        out["partial"] = True
    return out


def is_whole(manifest: Mapping[str, Any]) -> bool:
    """Whether a manifest describes the stage's output: every artifact a stage built, and a
    copy that left out only what no consumer reads (:func:`without`); not one that kept only
    its logs (``partial``: a bundle's policy, :mod:`craft_cli.cache.bundle`)."""
    return manifest.get("partial") is not True


def read_summary(artifact: Path) -> dict[str, Any]:
    """The stage's ``summary.json`` of an artifact ({} when it wrote none)."""
    try:
        with open(Path(artifact) / SUMMARY, encoding="utf-8") as f:
            summary = json.load(f)
    except (OSError, ValueError):
        return {}
    return summary if isinstance(summary, dict) else {"summary": summary}


def cheap_check(artifact: Path, manifest: Mapping[str, Any]) -> str | None:
    """None when every listed file exists with its listed size, else what is wrong."""
    files = manifest.get("files")
    if not isinstance(files, dict):
        return "manifest lists no files"
    for rel, meta in files.items():
        target = safe_member(artifact, rel)
        if target is None:
            return f"{rel}: manifest entry outside the artifact"
        try:
            size = target.stat().st_size
        except OSError:
            return f"{rel}: missing"
        if isinstance(meta, dict) and size != meta.get("size"):
            return f"{rel}: size {size} != {meta.get('size')}"
    return total_problem(manifest)


def total_problem(manifest: Mapping[str, Any]) -> str | None:
    """What is wrong with a manifest's total_bytes (None: absent, or its files' sizes'
    sum); its files' sizes are checked first."""
    total = manifest.get("total_bytes")
    sizes = [m.get("size") for m in (manifest.get("files") or {}).values() if isinstance(m, dict)]
    listed = sum(x for x in sizes if isinstance(x, int) and not isinstance(x, bool))
    if total is not None and (not isinstance(total, int) or isinstance(total, bool)
                              or total != listed):
        return f"manifest total_bytes {total!r} != its files' {listed} bytes"
    return None


def manifest_bytes(manifest: Mapping[str, Any]) -> int:
    """An artifact's size as its manifest says (total_bytes), 0 where that is not a count
    (``cheap_check`` names such a manifest)."""
    total = manifest.get("total_bytes")
    return total if isinstance(total, int) and not isinstance(total, bool) and total >= 0 else 0


def dir_size(path: Path) -> int:
    total = 0
    for p in Path(path).rglob("*"):
        try:
            if p.is_file() and not p.is_symlink():
                total += p.stat().st_size
        except OSError:
            pass
    return total


def timestamp_now() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="milliseconds")


# --------------------------------------------------------------------------------------------
# locks


@contextmanager
def file_lock(path: Path, on_wait: Callable[[], None] | None = None) -> Iterator[None]:
    """Hold an exclusive ``fcntl.flock`` on ``path`` (created if absent) for the ``with`` body.

    ``on_wait`` is called once if the lock is busy, before blocking. The lock file may be
    removed by ``gc`` between our open and our lock; re-open until the locked inode is the one
    the path names.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    waited = False
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                if on_wait is not None and not waited:
                    on_wait()
                waited = True
                fcntl.flock(fd, fcntl.LOCK_EX)
            try:
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)
    try:
        yield
    finally:
        os.close(fd)  # closing the last descriptor releases the flock


def try_lock(path: Path) -> int | None:
    """A non-blocking flock on an existing lock file: its fd, or None when busy / absent."""
    try:
        fd = os.open(path, os.O_RDWR)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def build_time(manifest: dict | None) -> tuple[float | None, tuple[float, float] | None]:
    """An artifact's build time [s] and its start and end [POSIX s], from its manifest's
    ``timings`` (None where not recorded)."""
    from datetime import datetime

    timings = (manifest or {}).get("timings")
    timings = timings if isinstance(timings, dict) else {}
    wall = timings.get("wall_s")
    wall = float(wall) if isinstance(wall, (int, float)) and not isinstance(wall, bool) else None
    try:
        start, end = (datetime.fromisoformat(timings[k]).timestamp() for k in ("start", "end"))
    except (KeyError, TypeError, ValueError):
        return wall, None
    return wall, ((start, end) if end >= start else None)


def cpu_seconds() -> float:
    """User + system CPU time [s] of this process (every thread) and of its children that have
    ended and been waited for (a stage's worker pools, once shut down). A stage's difference of
    two readings is its CPU cost: what it ran, not how long it waited beside other work or was
    stopped (SIGSTOP); a remote Dask cluster's work is not in it."""
    import resource

    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(
        resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def cpu_time(manifest: dict | None) -> float | None:
    """An artifact's CPU time [s] from its manifest's ``timings`` (None where not recorded:
    artifacts built before it was)."""
    timings = (manifest or {}).get("timings")
    cpu = timings.get("cpu_s") if isinstance(timings, dict) else None
    return float(cpu) if isinstance(cpu, (int, float)) and not isinstance(cpu, bool) else None


def busy_seconds(spans) -> float:
    """The length of the union of the intervals: the wall time they occupied, overlaps once."""
    total, end = 0.0, float("-inf")
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total
