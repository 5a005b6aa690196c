"""The raw episode file that collect writes and convert reads (docs/ARCHITECTURE.md).

One HDF5 file per episode, each stream at its own rate with its own timestamps:
``/follower`` (500 Hz), ``/leader`` (250 Hz), ``/command`` (the policy rate: the commands a_k
the follower executed, :mod:`stages.command`), ``/camera/<name>`` (30 Hz). Every sample is
stamped with the instant it was read at, before that physics step ran. Built in memory and written
by :func:`stages.data.files.write_bytes_atomic`, so a file that exists is whole and a full disk
is one clean ``OSError``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from stages.data.files import memory_name, write_bytes_atomic

RAW_SCHEMA = "craft-raw/2"  # 2: the command stream; samples read before each step


def episode_path(episodes_dir: Path, seed: int) -> Path:
    return episodes_dir / f"episode_{seed:06d}.h5"


def write_episode(path: Path, streams: dict[str, dict[str, np.ndarray]], attrs: dict[str, Any]) -> None:
    """Write ``streams`` (``{"follower": {...}, "leader": {...}, "command": {...},
    "camera/<name>": {...}}``).

    Images (``rgb``) are stored one frame per chunk, gzip-compressed; everything is
    fletcher32-checksummed. ``attrs`` go on the root; dicts are stored as JSON.
    """
    import h5py

    with h5py.File(memory_name(path), "w", driver="core", backing_store=False) as f:  # in memory only
        f.attrs["schema"] = RAW_SCHEMA
        for key, value in attrs.items():
            f.attrs[key] = json.dumps(value) if isinstance(value, dict) else value
        for group, fields in streams.items():
            g = f.require_group(group)
            for name, array in fields.items():
                if name == "rgb":
                    g.create_dataset(name, data=array, chunks=(1, *array.shape[1:]),
                                     compression="gzip", compression_opts=1, fletcher32=True)
                else:
                    dtype = np.float64 if name == "t" else np.float32
                    g.create_dataset(name, data=np.asarray(array, dtype=dtype), fletcher32=True)
        f.flush()
        image = f.id.get_file_image()
    write_bytes_atomic(path, image)


def read_attrs(path: Path) -> dict[str, Any] | None:
    """The root attributes of a finished episode file, or None if it is unreadable."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("schema") != RAW_SCHEMA:
                return None
            return {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()}
    except OSError:
        return None
