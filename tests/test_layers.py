"""Imports point down only: every ``import`` in ``stages/`` and ``craft_cli/`` (function-local
ones included), walked from the source, against the layers of docs/ARCHITECTURE.md; and no
cycle among the modules."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from stages.registry import STAGES

ROOT = Path(__file__).resolve().parents[1]

# the stage layer: every stage's module (the registry's), the train stage's edges, the registry
STAGE_LAYER = (*sorted({s.module for s in STAGES.values()}), "stages.train_io", "stages.registry")
# a layer -> the layers it may import (besides itself); a module's layer is its longest prefix
MAY_IMPORT = {
    "stages.common": (),
    "stages.sim": ("stages.common",),
    "stages.data": ("stages.common",),
    "stages.tasks": ("stages.common", "stages.sim"),
    # the policy acts on this robot: an end-effector chunk becomes joint targets by its IK
    "stages.policy": ("stages.common", "stages.data", "stages.sim"),
    **{m: ("stages.common", "stages.sim", "stages.data", "stages.tasks", "stages.policy",
           *STAGE_LAYER) for m in STAGE_LAYER},
    # the gymnasium environments: the tasks' worlds stepped as craft eval steps them
    "stages.gym_env": ("stages.common", "stages.sim", "stages.data", "stages.tasks",
                       "stages.evaluate"),
    # the ecosystem's formats sit on craft's own dataset files, never the reverse
    "stages.data.interop": ("stages.common", "stages.data"),
    # the cache knows the stages (their registry, for the keys' code digests), not the CLI
    "craft_cli.cache": ("stages",),
    "craft_cli.commands": ("stages", "craft_cli"),
    "craft_cli": ("stages",),
    "stages": (),
}
# within a layer's own prefix, what a grouped package may not reach back into
NOT_INTO = {
    "stages.data": ("stages.data.interop",),  # the core formats never import an interop one
    "craft_cli": ("craft_cli.commands",),  # only the app registers the commands
}
TOP = ("craft_cli.app",)  # imports the commands


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted([*ROOT.glob("stages/**/*.py"), *ROOT.glob("craft_cli/**/*.py")]):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()
ROOT_PACKAGES = ("stages", "craft_cli")  # empty: ``from stages import train`` imports stages.train


def _resolve(name: str) -> str | None:
    """The module of ``name`` (a module, or a name inside one), None outside the project."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        if ".".join(parts[:i]) in MODULES:
            return ".".join(parts[:i])
    return None


def _imports(module: str) -> set[str]:
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            names = [base, *(f"{base}.{a.name}" for a in node.names)]
        else:
            continue
        found |= {r for r in map(_resolve, names)
                  if r is not None and r != module and r not in ROOT_PACKAGES}
    return found


GRAPH = {m: _imports(m) for m in MODULES}


def _layer(module: str) -> str:
    return max((layer for layer in MAY_IMPORT if module == layer or module.startswith(layer + ".")),
               key=len, default=module)


def _within(module: str, layers: tuple[str, ...]) -> bool:
    return any(module == la or module.startswith(la + ".") for la in layers)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down(module: str) -> None:
    layer = _layer(module)
    assert layer in MAY_IMPORT, f"{module} is in no layer of MAY_IMPORT"
    allowed = (layer, *MAY_IMPORT[layer])
    wrong = sorted(m for m in GRAPH[module] if not _within(m, allowed))
    assert not wrong, f"{module} (layer {layer}) imports {wrong}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_grouped_packages_are_not_reached_into(module: str) -> None:
    layer = _layer(module)
    banned = () if module in TOP else NOT_INTO.get(layer, ())
    wrong = sorted(m for m in GRAPH[module] if _within(m, banned))
    assert not wrong, f"{module} (layer {layer}) imports {wrong}"


def test_sim_imports_nothing_above_it() -> None:
    above = ("stages.tasks", "stages.policy", "stages.data", *STAGE_LAYER, "craft_cli")
    wrong = {m: sorted(i for i in GRAPH[m] if _within(i, above))
             for m in GRAPH if _within(m, ("stages.sim",))}
    assert not {m: i for m, i in wrong.items() if i}


def test_no_import_cycle() -> None:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in GRAPH:
        if v not in index:
            visit(v)
    assert not cycles


def test_no_module_getattr() -> None:
    """A module's names are its own (a lazy ``__getattr__`` re-export hid a cycle); an import
    under ``TYPE_CHECKING`` counts as an import above, so it cannot hide one either."""
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
        assert "__getattr__" not in functions, module


def test_the_policy_layer_reads_no_config_of_the_stages_above_it() -> None:
    """stages/policy types what it reads with its own configs (stages.policy.config): no
    module of it names a class defined in a stage module (TrainConfig, PretrainConfig, ...)."""
    above = {node.name for m in STAGE_LAYER for node in ast.walk(ast.parse(
        MODULES[m].read_text(encoding="utf-8"))) if isinstance(node, ast.ClassDef)}
    assert {"TrainConfig", "PretrainConfig"} <= above
    named = {(m, node.id if isinstance(node, ast.Name) else node.attr)
             for m in MODULES if _within(m, ("stages.policy",))
             for node in ast.walk(ast.parse(MODULES[m].read_text(encoding="utf-8")))
             if isinstance(node, (ast.Name, ast.Attribute))
             and (node.id if isinstance(node, ast.Name) else node.attr) in above}
    assert not named, named


def test_one_list_of_stages() -> None:
    """The registry is the only list of stages: no module of craft_cli or stages writes the
    stages' names out as a collection of its own."""
    names = set(STAGES)
    lists = []
    for m, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
                items = {e.value for e in node.elts if isinstance(e, ast.Constant)}
            elif isinstance(node, ast.Dict):
                items = {k.value for k in node.keys if isinstance(k, ast.Constant)}
            else:
                continue
            if len(items & names) >= 4:
                lists.append((m, node.lineno, sorted(items & names)))
    assert not lists, lists
