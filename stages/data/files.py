"""HDF5 files as craft writes and reads them, and the small helpers the formats share.

HDF5 files are built in memory (h5py's ``core`` driver without a backing store, named by
:func:`memory_name`) and written with plain file I/O by
:func:`stages.common.files.write_bytes_atomic`: HDF5 that hits a full disk while writing can
leave its objects unclosable and crash the process at exit; this way a full disk is one
``OSError`` naming the file, and the target is either whole or absent.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any


def memory_name(path: Path) -> str:
    """A unique name for an in-memory HDF5 file that will become ``path`` (never on disk)."""
    return f"{path.name}.in-memory-{uuid.uuid4().hex[:12]}"


def attr_text(value: Any) -> str:
    """An HDF5 attribute (or any value) as text: bytes decoded as UTF-8."""
    return value.decode() if isinstance(value, bytes) else str(value)


def demo_sort_key(name: str) -> tuple[int, str]:
    """Demos in index order (``demo_2`` before ``demo_10``), names without an index last."""
    suffix = name.rsplit("_", 1)[-1]
    return (int(suffix), name) if suffix.isdigit() else (1 << 62, name)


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
