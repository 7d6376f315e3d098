"""The package's import graph is layered: no circle, and no import runs from a lower layer up to a higher one.

Every `import` / `from ... import` statement of src/tpsdrive counts, in-function ones included (an import
hidden in a function is still a dependency, and hiding one is how circles used to be papered over). Only
imports under `if TYPE_CHECKING:` are left out: they exist for annotations and never run.

Layers, lowest first (a module may import its own layer and the ones below it):

    floor        constants, errors, fileio, frames, types, keys, configio, pretrained
    data         the datasets, the synthetic world, the BEV rasteriser
    models       perception (CenterPoint), tokenizer, planner
    eval         metrics, scoring and the baselines
    vlm          backbone, TPS-Drive model, decoding, inference
    rl           rewards, rollouts and the GRPO objective
    configs      config (the composition root's dataclasses) and training.configuration
    training     the stages and their loop
    apps         experiments, viz, demo, closedloop
    cli
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = "tpsdrive"
SRC = Path(__file__).resolve().parents[1] / "src" / PACKAGE

# (module prefix, layer); the longest matching prefix wins.
LAYERS = (
    ("tpsdrive", 0),  # the package's __init__ (imports nothing)
    ("tpsdrive.constants", 0), ("tpsdrive.errors", 0), ("tpsdrive.fileio", 0), ("tpsdrive.frames", 0),
    ("tpsdrive.types", 0), ("tpsdrive.keys", 0), ("tpsdrive.configio", 0), ("tpsdrive.pretrained", 0),
    ("tpsdrive.data", 1),
    ("tpsdrive.perception", 2), ("tpsdrive.tokenizer", 2), ("tpsdrive.planner", 2),
    ("tpsdrive.eval", 3),
    ("tpsdrive.vlm", 4),
    ("tpsdrive.rl", 5),
    ("tpsdrive.config", 6), ("tpsdrive.training.configuration", 6),
    ("tpsdrive.training", 7),
    ("tpsdrive.experiments", 8), ("tpsdrive.viz", 8), ("tpsdrive.demo", 8), ("tpsdrive.closedloop", 8),
    ("tpsdrive.cli", 9),
)


def _modules() -> dict[str, Path]:
    out = {}
    for p in SRC.rglob("*.py"):
        parts = list(p.relative_to(SRC.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the import nodes under `if TYPE_CHECKING:` (annotation-only)."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, (ast.Name, ast.Attribute)):
            name = node.test.id if isinstance(node.test, ast.Name) else node.test.attr
            if name == "TYPE_CHECKING":
                skip.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    return skip


def _targets(module: str, node: ast.Import | ast.ImportFrom, is_pkg: bool, modules: dict) -> list[str]:
    """The package modules an import statement loads (a `from pkg import name` of a submodule names it)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        if node.level:
            base = module.split(".")
            base = base[: len(base) - node.level + (1 if is_pkg else 0)]
            source = ".".join(base + ([node.module] if node.module else []))
        else:
            source = node.module or ""
        names = [f"{source}.{a.name}" if f"{source}.{a.name}" in modules else source for a in node.names]
    out = []
    for name in names:
        if name != PACKAGE and not name.startswith(PACKAGE + "."):
            continue
        while name not in modules and "." in name:
            name = name.rsplit(".", 1)[0]
        out.append(name)
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports (at any depth of its body, TYPE_CHECKING blocks aside)."""
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        skip = _type_checking_nodes(tree)
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in skip:
                graph[module].update(t for t in _targets(module, node, path.name == "__init__.py", modules) if t != module)
    return graph


def layer(module: str) -> int:
    best = max((p for p, _ in LAYERS if module == p or module.startswith(p + ".")), key=len)
    return dict(LAYERS)[best]


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        found.append(sorted(comp))
    return found


def test_every_module_has_a_layer():
    for module in _modules():
        assert layer(module) is not None, module


def test_no_import_circle():
    assert _cycles(import_graph()) == []


def test_no_import_runs_up_the_layers():
    graph = import_graph()
    upward = sorted(f"{m} (layer {layer(m)}) imports {t} (layer {layer(t)})"
                    for m, targets in graph.items() for t in targets if layer(t) > layer(m))
    assert upward == []


def test_the_checker_sees_a_circle_and_an_upward_import():
    """The checker itself: a planted circle is found, and an in-function import counts."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    modules = {"tpsdrive.data.x": Path("x"), "tpsdrive.vlm.y": Path("y"), "tpsdrive.data": Path("i")}
    tree = ast.parse("def f():\n    from ..vlm import y\n")
    node = next(n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom))
    assert _targets("tpsdrive.data.x", node, False, modules) == ["tpsdrive.vlm.y"]
    assert layer("tpsdrive.data.x") < layer("tpsdrive.vlm.y")
    typed = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..vlm import y\n")
    assert len(_type_checking_nodes(typed)) > 0


def test_every_module_of_the_package_imports():
    """A relative import with one dot too few (`..keys` in a sub-sub-package) passes the graph walk above and
    fails only when its module is imported: import them all."""
    import importlib
    import pkgutil

    import tpsdrive

    failed = {}
    for info in pkgutil.walk_packages(tpsdrive.__path__, f"{PACKAGE}."):
        try:
            importlib.import_module(info.name)
        except Exception as e:  # noqa: BLE001 - report every module that fails, with its error
            failed[info.name] = repr(e)
    assert failed == {}
