"""Cache keys: the canonical JSON of everything a stage's output depends on, hashed.

The key of a stage run is the sha256 of :func:`key_material`: the stage name, its schema
version, ``asdict(config)``, the *keys* of its input artifacts, the package version and a digest
of the package source. An input's digest is its upstream key, so every key of a pipeline can be
computed before anything runs (``--dry-run``).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import importlib.util
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

SOURCE_PACKAGES = ("craft_cli", "stages")
InputKeys = Mapping[str, "str | Sequence[str]"]


def package_version() -> str:
    """The version of the craft package (part of every key)."""
    from craft_cli import __version__

    return __version__


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """sha256 over every ``.py`` file of ``craft_cli/`` and ``stages/`` (path + bytes), once per process."""
    h = hashlib.sha256()
    for package in SOURCE_PACKAGES:
        spec = importlib.util.find_spec(package)
        roots = list(spec.submodule_search_locations or []) if spec else []
        for root in map(Path, roots):
            for path in sorted(root.rglob("*.py")):
                h.update(f"{package}/{path.relative_to(root).as_posix()}\0".encode())
                h.update(path.read_bytes())
                h.update(b"\0")
    return h.hexdigest()


def json_default(obj: Any) -> Any:
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    raise TypeError(f"cannot put {type(obj).__name__} {obj!r} into a cache key")


def canonical_json(obj: Any) -> str:
    """The one serialisation that keys are computed from: sorted keys, no whitespace."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      default=json_default, allow_nan=True)


def config_dict(config: Any) -> dict[str, Any]:
    """``asdict(config)`` normalised through JSON (tuples become lists), as stored in manifests."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        raw: Any = dataclasses.asdict(config)
    elif isinstance(config, Mapping):
        raw = dict(config)
    else:
        raise TypeError(f"a stage config must be a dataclass or a mapping, got {type(config).__name__}")
    return json.loads(canonical_json(raw))


def key_material(stage: str, config: Any, input_keys: InputKeys,
                 schema_version: int | str = 1) -> dict[str, Any]:
    """Everything a stage's output depends on; :func:`compute_key` hashes it."""
    inputs = {name: (k if isinstance(k, str) else list(k)) for name, k in input_keys.items()}
    return {
        "stage": stage,
        "schema_version": schema_version,
        "config": config_dict(config),
        "inputs": inputs,
        "package_version": package_version(),
        "source_digest": source_digest(),
    }


def compute_key(stage: str, config: Any, input_keys: InputKeys,
                schema_version: int | str = 1) -> str:
    """The cache key (64 hex chars) of running ``stage`` with ``config`` on inputs of these keys."""
    material = key_material(stage, config, input_keys, schema_version)
    return hashlib.sha256(canonical_json(material).encode()).hexdigest()
