"""The import graph of ``oetr``, ``datagen`` and ``training``, read from the sources with :mod:`ast`: no cycle
between modules or between folders, the packages layered (``training -> datagen -> oetr``), no import pointing
up a package's declared order of folders (:data:`ORDERS`), and ``oetr match`` reaching nothing of the evaluation.

Every import counts, at any level (module top, ``TYPE_CHECKING`` blocks, lazy imports inside functions),
relative ones resolved. A *unit* is a folder (a sub-package: ``oetr.geometry``); a module at the top of a
package (``datagen/scene.py``, ``datagen/config.py``) is a unit of its own. Run ``python
tests/test_import_graph.py`` for the figures (modules, units, layers, edges).
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("oetr", "datagen", "training")
# Which package may import which (anything not listed is forbidden).
ALLOWED = {"oetr": {"oetr"}, "datagen": {"datagen", "oetr"}, "training": {"training", "datagen", "oetr"}}
# The units of each package, lowest first: a unit imports only units before it (and itself).
ORDERS = {
    "oetr": [
        "oetr",  # __init__: the version
        "oetr.utils",
        "oetr.geometry",
        "oetr.data",
        "oetr.model",
        "oetr.matchers",
        "oetr.guidance",
        "oetr.pair_selection",
        "oetr.hloc",
        "oetr.sfm",
        "oetr.eval",
        "oetr.cli",
    ],
    "datagen": [
        "datagen",  # __init__: the version
        "datagen.errors",
        "datagen.io",
        "datagen.megadepth_layout",
        "datagen.cache",
        "datagen.timing",
        "datagen.config",
        "datagen.point_depth",
        "datagen.scene",
        "datagen.colmap_model",
        "datagen.workers",
        "datagen.synth",
        "datagen.sources",
        "datagen.training_pairs",
        "datagen.build",
        "datagen.report",
        "datagen.photos",
        "datagen.cli",
    ],
    "training": [
        "training",
        "training.augment",
        "training.callbacks",
        "training.processing",
        "training.data",
        "training.module",
        "training.cli",
    ],
}
# What ``oetr match`` may never reach, even lazily: the evaluation and the shard reader (webdataset).
MATCH_COMMAND = "oetr.cli.match"
NOT_FOR_MATCHING = ("oetr.eval", "oetr.data.shard_specs", "oetr.data.shard_samples")
PYCOLMAP_GUARD = "oetr.utils.colmap"  # the one module that imports pycolmap (after cv2)


def modules() -> dict[str, tuple[Path, bool]]:
    """Dotted name -> (file, is a package ``__init__``) of every module of :data:`PACKAGES`."""
    found = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_package = parts[-1] == "__init__"
            found[".".join(parts[:-1] if is_package else parts)] = (path, is_package)
    return found


def import_edges(found: dict[str, tuple[Path, bool]]) -> dict[str, set[str]]:
    """Module -> the modules of :data:`PACKAGES` it imports (a name imported from a package counts as its
    submodule when there is one, else as the package)."""

    def known(name: str | None) -> str | None:
        while name and name not in found:
            name = name.rpartition(".")[0]
        return name or None

    edges: dict[str, set[str]] = defaultdict(set)
    for module, (path, is_package) in found.items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [known(alias.name) for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = module.split(".") if is_package else module.split(".")[:-1]
                    base = base[: len(base) - node.level + 1]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module
                if known(source) is None:
                    continue
                targets = [known(f"{source}.{alias.name}") or known(source) for alias in node.names]
            edges[module].update(t for t in targets if t and t != module)
    return edges


def unit(module: str, found: dict[str, tuple[Path, bool]]) -> str:
    """The folder of ``module`` (a sub-package), or the module itself at the top of a package."""
    _, is_package = found[module]
    if is_package:
        return module
    parent = module.rpartition(".")[0]
    return module if parent in PACKAGES else parent


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index, low, stack, on_stack, found, counter = {}, {}, [], set(), [], [0]
    nodes = set(edges) | {t for ts in edges.values() for t in ts}

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return sorted(found)


def layers(edges: dict[str, set[str]]) -> int:
    """The number of import layers: the longest import chain, cycles condensed into one node."""
    component = {v: i for i, c in enumerate(cycles(edges)) for v in c}

    def node(v):
        return component.get(v, v)

    dag: dict[object, set[object]] = defaultdict(set)
    for v, ts in edges.items():
        dag[node(v)].update(node(t) for t in ts if node(t) != node(v))
    depth: dict[object, int] = {}

    def height(v):
        if v not in depth:
            depth[v] = 0
            depth[v] = 1 + max((height(t) for t in dag.get(v, ())), default=0)
        return depth[v]

    return max((height(v) for v in list(dag)), default=0)


def graph():
    found = modules()
    module_edges = import_edges(found)
    unit_edges: dict[str, set[str]] = defaultdict(set)
    for v, ts in module_edges.items():
        unit_edges[unit(v, found)].update(unit(t, found) for t in ts if unit(t, found) != unit(v, found))
    return found, module_edges, unit_edges


def figures() -> str:
    found, module_edges, unit_edges = graph()
    units = {unit(m, found) for m in found}
    return (
        f"{len(found)} modules, {sum(map(len, module_edges.values()))} module edges, "
        f"{layers(module_edges)} module layers, {len(cycles(module_edges))} module cycles; "
        f"{len(units)} units (folders and top-level modules), {sum(map(len, unit_edges.values()))} unit edges, "
        f"{layers(unit_edges)} unit layers, {len(cycles(unit_edges))} unit cycles"
    )


def test_no_cycle_between_modules():
    _, module_edges, _ = graph()
    assert not (found := cycles(module_edges)), f"module import cycles: {found} ({figures()})"


def test_no_cycle_between_folders():
    _, _, unit_edges = graph()
    assert not (found := cycles(unit_edges)), f"folder import cycles: {found} ({figures()})"


def test_packages_are_layered():
    _, module_edges, _ = graph()
    bad = sorted(
        f"{v} -> {t}" for v, ts in module_edges.items() for t in ts if t.split(".")[0] not in ALLOWED[v.split(".")[0]]
    )
    assert not bad, f"imports across the package layers (training -> datagen -> oetr): {bad} ({figures()})"


@pytest.mark.parametrize("package", sorted(ORDERS))
def test_folders_import_only_down(package):
    found, _, unit_edges = graph()
    order = ORDERS[package]
    units = sorted({unit(m, found) for m in found if m.split(".")[0] == package})
    unplaced = [u for u in units if u not in order]
    rank = {u: i for i, u in enumerate(order)}
    up = sorted(f"{v} -> {t}" for v, ts in unit_edges.items() if v in rank for t in ts if rank.get(t, -1) > rank[v])
    assert not unplaced and not up, (
        f"{package} units missing from its order: {unplaced}; imports pointing up the order {order}: {up} ({figures()})"
    )


def test_match_command_reaches_no_evaluation():
    """``oetr match`` guides with the modes of :mod:`oetr.guidance.modes`; nothing it imports, at any level,
    is the evaluation or the shard reader."""
    found, module_edges, _ = graph()
    assert MATCH_COMMAND in found, f"no module {MATCH_COMMAND}"
    reached, todo = set(), [MATCH_COMMAND]
    while todo:
        for target in module_edges.get(todo.pop(), ()):
            if target not in reached:
                reached.add(target)
                todo.append(target)
    bad = sorted(m for m in reached if m.startswith(NOT_FOR_MATCHING))
    assert not bad, f"{MATCH_COMMAND} reaches {bad} ({figures()})"


def test_pycolmap_is_imported_in_one_place():
    """pycolmap before cv2 makes ``cv2.imwrite`` of PNG files abort the process: every module takes pycolmap from
    :mod:`oetr.utils.colmap`, which imports cv2 first."""
    found = modules()
    importers = sorted(
        module
        for module, (path, _) in found.items()
        for node in ast.walk(ast.parse(path.read_text(), str(path)))
        if (isinstance(node, ast.Import) and any(alias.name.split(".")[0] == "pycolmap" for alias in node.names))
        or (isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "pycolmap")
    )
    assert set(importers) == {PYCOLMAP_GUARD}, f"modules importing pycolmap themselves: {importers}"


if __name__ == "__main__":
    print(figures())
    found, module_edges, unit_edges = graph()
    for c in cycles(module_edges):
        print("module cycle:", " <-> ".join(c))
    for c in cycles(unit_edges):
        print("unit cycle:", " <-> ".join(c))
