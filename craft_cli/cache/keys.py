"""Cache keys: the canonical JSON of everything a stage's output depends on, hashed.

The key of a stage run is the sha256 of :func:`key_material`: the stage name, its schema
version, ``asdict(config)``, the *keys* of its input artifacts, the package version and a digest
of the source the stage runs (:func:`source_digest`). An input's digest is its upstream key, so
every key of a pipeline can be computed before anything runs (``--dry-run``); a plain file given
as an input (a user's dataset: ``convert --from robomimic FILE``, ``train FILE.hdf5``) is keyed
by its content instead, ``sha256:<hex>`` (:func:`craft_cli.cache.files.file_key`), and a user's
dataset directory (``convert --from lerobot DIR``) by the content of its files,
``sha256-tree:<hex>`` (:func:`craft_cli.cache.files.tree_key`).

The source a stage runs is its module and, transitively, every ``stages`` module it imports
(read from the import statements anywhere in each file, function-local ones included); a
subpackage it touches counts whole (one of its modules may import another lazily),
and the packages' ``__init__`` files count. Editing the report leaves the keys of collect,
convert and train alone; editing the policy changes train's and eval's, not collect's.
"""

from __future__ import annotations

import ast
import dataclasses
import enum
import functools
import hashlib
import importlib.util
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from stages.registry import STAGES

SOURCE_PACKAGES = ("craft_cli", "stages")
ROOT_PACKAGE = "stages"
InputKeys = Mapping[str, "str | Sequence[str]"]


def package_version() -> str:
    """The version of the craft package (part of every key)."""
    from craft_cli import __version__

    return __version__


@functools.cache
def source_digest(stage: str | None = None) -> str:
    """sha256 over the source files ``stage`` runs (:func:`stage_sources`; path + bytes), or
    over every ``.py`` file of ``craft_cli/`` and ``stages/`` for a stage this table does not
    know (``None`` too). Once per process and stage."""
    return digest_files(stage_sources(stage) if stage in STAGES else _all_sources())


def digest_files(files: Sequence[tuple[str, Path]]) -> str:
    """sha256 over (name, bytes) of ``files``, in order."""
    h = hashlib.sha256()
    for name, path in files:
        h.update(f"{name}\0".encode())
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def _package_root(package: str) -> Path | None:
    spec = importlib.util.find_spec(package)
    roots = list(spec.submodule_search_locations or []) if spec else []
    return Path(roots[0]) if roots else None


def _all_sources() -> list[tuple[str, Path]]:
    out = []
    for package in SOURCE_PACKAGES:
        root = _package_root(package)
        if root is not None:
            out += [(f"{package}/{p.relative_to(root).as_posix()}", p)
                    for p in sorted(root.rglob("*.py"))]
    return out


def stage_sources(stage: str, root: Path | None = None) -> list[tuple[str, Path]]:
    """(``stages/<relative path>``, path) of every file ``stage``'s module imports, transitively,
    sorted; see the module docstring for the rule. root: the ``stages`` package directory
    (default: the imported one)."""
    root = Path(root) if root is not None else _package_root(ROOT_PACKAGE)
    if root is None:
        return []

    def path_of(module: str) -> Path | None:
        rel = Path(*module.split(".")[1:])
        for candidate in (root / rel / "__init__.py", (root / rel).with_suffix(".py")):
            if candidate.is_file():
                return candidate
        return None

    seen: dict[str, Path] = {}
    todo = [STAGES[stage].module]
    while todo:
        module = todo.pop()
        path = path_of(module)
        if path is None or module in seen:
            continue
        seen[module] = path
        parts = module.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]  # the parent packages
        if path.name == "__init__.py" and len(parts) > 1:  # a subpackage counts whole
            pkg = path.parent
            todo += [".".join([*parts, *p.relative_to(pkg).with_suffix("").parts])
                     for p in pkg.rglob("*.py") if p.name != "__init__.py"]
            todo += [".".join([*parts, *p.parent.relative_to(pkg).parts])
                     for p in pkg.rglob("__init__.py") if p.parent != pkg]
        todo += _imports(path, module)
    return sorted((f"{ROOT_PACKAGE}/{p.relative_to(root).as_posix()}", p)
                  for p in seen.values())


def _imports(path: Path, module: str) -> list[str]:
    """The ``stages`` modules named by the import statements of ``path`` (any depth)."""
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*up, *([base] if base else [])])
            out.append(base)
            out += [f"{base}.{a.name}" for a in node.names]  # `from pkg import module`
    return [m for m in out if m == ROOT_PACKAGE or m.startswith(ROOT_PACKAGE + ".")]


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
        "source_digest": source_digest(stage),
    }


def compute_key(stage: str, config: Any, input_keys: InputKeys,
                schema_version: int | str = 1) -> str:
    """The cache key (64 hex chars) of running ``stage`` with ``config`` on inputs of these keys."""
    material = key_material(stage, config, input_keys, schema_version)
    return hashlib.sha256(canonical_json(material).encode()).hexdigest()
