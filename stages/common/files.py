"""Writing a finished file or directory: a temp name beside the target, fsync, ``os.replace``.

Every writer in craft (datasets, raw episodes, checkpoints, logs rewritten on resume, manifests,
exports) names its temporary ``.<target's name>.tmp-<pid>-<8 hex>`` beside the target: hidden,
unique to the writer, and recognised by :func:`is_temp_name`, so the cache removes the debris of
a killed writer and never hashes it into an artifact. A target that exists is whole; a failed
write (a full disk) leaves no temp file, the target as it was, and an OSError naming the target.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TEMP_TAG = ".tmp-"
_TEMP_NAME = re.compile(r"^\..+\.tmp-\d+-[0-9a-f]{8}$")


def temp_name(path: Path) -> Path:
    """The temp name of a writer of ``path``: ``.<name>.tmp-<pid>-<8 hex>`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}{TEMP_TAG}{os.getpid()}-{uuid.uuid4().hex[:8]}")


def is_temp_name(name: str) -> bool:
    """Whether a file or directory name is a writer's temp name (:func:`temp_name`)."""
    return _TEMP_NAME.match(name) is not None


def stale_temps(path: Path) -> list[Path]:
    """The temp files and directories of earlier writers of ``path`` (killed ones' debris)."""
    path = Path(path)
    return sorted(p for p in path.parent.glob(f".{path.name}{TEMP_TAG}*") if is_temp_name(p.name))


@contextmanager
def atomic_file(path: Path) -> Iterator[Path]:
    """``with atomic_file(path) as tmp:`` write ``tmp``; when the block ends without an error it
    is fsynced and becomes ``path``; in every case no temp file stays. An OSError names
    ``path``."""
    path = Path(path)
    tmp = temp_name(path)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        raise OSError(e.errno, e.strerror or str(e), str(path)) from e
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_file(path) as tmp, open(tmp, "wb") as out:
        out.write(data)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path: Path, obj: Any, default: Callable[[Any], Any] | None = None) -> None:
    """Write ``obj`` as JSON (indent 2, sorted keys, a final newline) to ``path`` atomically;
    ``default`` as ``json.dumps``'s."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True, default=default) + "\n")


@contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """``with atomic_dir(path) as tmp:`` fill the directory ``tmp``; when the block ends without
    an error it is renamed to ``path`` (which must not exist, or be empty); the temp directory
    never stays."""
    path = Path(path)
    tmp = temp_name(path)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
