"""The package's architecture, read from its own imports (``ast``; module level and inside functions alike):

- every import points down the layers of :data:`LAYERS` or stays in its layer (never up), at the granularity of
  *units* (a top-level module, or a sub-package with all its modules);
- no circle: no strongly connected component of more than one module in the graph of module imports (those that
  run: an import under ``if TYPE_CHECKING:`` never does);
- every command-line verb lives in ``flashsr/commands/`` (the top layer), so that no library module imports it.
"""
from __future__ import annotations

import ast
from pathlib import Path

import flashsr

PACKAGE = Path(flashsr.__file__).parent

#: The layers, bottom to top: a unit imports only from its own layer and the ones below it. This is the one place
#: the order is written (README's package layout summarises it). ``__init__`` is ``flashsr/__init__.py``
#: (``__version__`` and the lazy public API).
LAYERS: tuple[tuple[str, ...], ...] = (
    # 1 core: plain functions on arrays, scan files, the error types and argument checks
    ("__init__", "errors", "hardware", "checks", "sensors", "io", "projection", "metrics", "surface", "confidence",
     "screen", "viz", "odometry", "flops"),
    # 2 decoders of captures and bags (points and sensors in, no model); the worker-thread helpers
    ("sources", "parallel"),
    # 3 nn modules, registry, checkpoint I/O (models/factory.py) and the shipped weights' table
    ("models",),
    # 4 datasets, preparation, the simulator
    ("data", "simulate"),
    # 5 compositions: inference, precision, evaluation, training, studies, benchmark, export
    ("infer", "precision", "evaluate", "train", "study", "bench", "export"),
    # 6 many files, streams, live sensors, the cluster runner
    ("batch", "stream", "live", "fleet"),
    # 7 argparse and one thin verb each; the only place that maps errors to exit codes
    ("commands", "cli"),
)
LEVEL = {unit: level for level, units in enumerate(LAYERS) for unit in units}


def module_name(path: Path) -> str:
    """``flashsr/models/factory.py`` -> ``flashsr.models.factory``; a package's ``__init__.py`` -> the package."""
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(f): f for f in sorted(PACKAGE.rglob("*.py"))}


def unit(module: str) -> str:
    """The layer unit of a module: ``flashsr.models.factory`` -> ``models``; ``flashsr`` -> ``__init__``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _typing_only(tree: ast.Module) -> set[int]:
    """Ids of the import nodes under ``if TYPE_CHECKING:`` (annotations only: never run)."""
    return {id(n) for block in ast.walk(tree) if isinstance(block, ast.If) and ast.unparse(block.test) in
            ("TYPE_CHECKING", "typing.TYPE_CHECKING") for stmt in block.body for n in ast.walk(stmt)}


def imported(module: str, path: Path, *, typing: bool = True) -> set[str]:
    """The flashsr modules ``module`` imports anywhere in its file (``from a import b`` names module ``a.b`` where
    that is a module, else ``a``); ``typing=False``: without those under ``if TYPE_CHECKING:``."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(), str(path))
    skip = set() if typing else _typing_only(tree)
    out = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            out |= {f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names}
    return {m for m in out if (m == "flashsr" or m.startswith("flashsr.")) and m != module}


#: Every import, for the layer rule (an annotation naming a type from above points up too) ...
GRAPH = {m: imported(m, f) for m, f in MODULES.items()}
#: ... and those that run, for circles (a ``TYPE_CHECKING`` import is how a module names a type that imports it).
RUNTIME_GRAPH = {m: imported(m, f, typing=False) for m, f in MODULES.items()}


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one node (Tarjan's algorithm, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, targets = work[-1]
            for target in targets:
                if target not in graph:
                    continue
                if target not in index:
                    index[target] = low[target] = len(index)
                    stack.append(target)
                    on_stack.add(target)
                    work.append((target, iter(sorted(graph[target]))))
                    break
                if target in on_stack:
                    low[node] = min(low[node], index[target])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return found


def test_every_unit_has_a_layer() -> None:
    missing = sorted({unit(m) for m in MODULES} - set(LEVEL))
    assert not missing, f"place these units in LAYERS: {missing}"


def test_no_import_points_up() -> None:
    up = sorted(f"{m} (layer {LEVEL[unit(m)] + 1}) -> {t} (layer {LEVEL[unit(t)] + 1})"
                for m, targets in GRAPH.items() for t in targets
                if unit(m) in LEVEL and unit(t) in LEVEL and LEVEL[unit(t)] > LEVEL[unit(m)])
    assert not up, f"{len(up)} import(s) point up:\n" + "\n".join(up)


def test_no_circles() -> None:
    found = circles(RUNTIME_GRAPH)
    assert not found, f"{len(found)} circle(s):\n" + "\n".join(" <-> ".join(c) for c in found)


def test_circles_are_found() -> None:
    """The detector itself: a ring of three is one circle, a chain none."""
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


#: The one verb outside ``commands/``: ``train.loop.simulate_data`` writes its data set by running this verb's
#: ``add_arguments``/``run`` (its options are the simulation's), so the verb stays beside the simulator, importing
#: only from below (:mod:`flashsr.checks`).
VERBS_ELSEWHERE = {"simulate": "flashsr.simulate.cli"}


def test_verbs_live_in_commands() -> None:
    from flashsr.cli import COMMANDS

    elsewhere = sorted(f"{verb}: {module}" for verb, (module, _) in COMMANDS.items()
                       if not module.startswith("flashsr.commands.") and VERBS_ELSEWHERE.get(verb) != module)
    assert not elsewhere, f"verbs outside flashsr/commands/: {elsewhere}"
    assert all(module in MODULES for module, _ in COMMANDS.values())
