"""Writing a finished file: bytes to a temp name beside the target, fsync, ``os.replace``.

HDF5 files are built in memory (h5py's ``core`` driver without a backing store) and written
here with plain file I/O: HDF5 that hits a full disk while writing can leave its objects
unclosable and crash the process at exit; this way a full disk is one ``OSError`` naming the
file, and the target is either whole or absent.
"""

from __future__ import annotations

import os
import uuid
from pathlib import Path


def memory_name(path: Path) -> str:
    """A unique name for an in-memory HDF5 file that will become ``path`` (never on disk)."""
    return f"{path.name}.in-memory-{uuid.uuid4().hex[:12]}"


def temp_name(path: Path) -> Path:
    """The temp name a writer of ``path`` uses (``.<name>.tmp-<pid>``, which the cache skips)."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically; on failure no temp file stays and the OSError
    names ``path``."""
    tmp = temp_name(path)
    try:
        with open(tmp, "wb") as out:
            out.write(data)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except OSError as e:
        raise OSError(e.errno, e.strerror or str(e), str(path)) from e
    finally:
        tmp.unlink(missing_ok=True)


def one_line(e: BaseException) -> str:
    """An exception's message on one line (h5py's span several)."""
    return " ".join(str(e).split())


def open_hdf5(path: Path, missing: str = "no such file"):
    """``h5py.File(path, "r")``, or BadInput (one line) for a missing file (``missing`` says
    what was expected), one that is not HDF5 or one truncated before its superblock."""
    import h5py

    from stages.common.errors import BadInput

    if not path.is_file():
        raise BadInput(f"{path}: {missing}")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise BadInput(f"{path}: not an HDF5 file or truncated ({one_line(e)})") from None
