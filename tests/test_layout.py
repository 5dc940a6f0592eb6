"""The package's layers import downwards only (parsed from the source, lazy imports included)."""

from __future__ import annotations

import ast
from pathlib import Path

import racjax

PACKAGE = Path(racjax.__file__).parent

#: bottom to top; a module may import its own layer and the layers before it, never later ones
LAYERS = (
    "_version",
    "_typing",
    "_config",
    "util",
    "model",
    "rbd",
    "ik",
    "rac",
    "batch",
    "redundancy",
    "maps",
    "design",
    "simulation",
    "tracking",
    "plotting",
    "paper",
    "mujoco_judge",
    "cli",
)


def imports_of(source: str, package: list[str]) -> list[tuple[int, str]]:
    """(line, absolute racjax module) of every import in a module of ``package``
    (e.g. ``["racjax", "maps"]``), function-level imports included."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("racjax"):
                continue
            if node.module is None or target == "racjax":  # ``from . import x``: sub-modules
                found += [(node.lineno, f"{target}.{a.name}") for a in node.names]
            else:
                found.append((node.lineno, target))
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.startswith("racjax")]
    return found


def upward_imports(source: str, module: str) -> list[str]:
    """Imports of ``module`` (dotted, e.g. ``racjax.maps.runner``) that point up the layers."""
    rank = {name: k for k, name in enumerate(LAYERS)}
    parts = module.split(".")
    package = parts if parts[-1] == "__init__" else parts[:-1]
    package = [p for p in package if p != "__init__"]
    own = parts[1]
    bad = []
    for line, target in imports_of(source, package):
        layer = target.split(".")[1] if "." in target else ""
        if layer not in rank:  # racjax itself or a name it re-exports: that imports everything
            bad.append(f"{module}:{line} imports {target} from the root package")
        elif rank[layer] > rank[own]:
            bad.append(f"{module}:{line} imports {target} (layer {layer!r} is above {own!r})")
    return bad


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        yield path, ".".join(rel.parts)


def test_every_module_is_in_a_layer():
    outside = {m.split(".")[1] for _, m in _modules()} - set(LAYERS) - {"__init__", "__main__"}
    assert not outside, f"modules outside the declared layers: {sorted(outside)}"


def test_imports_point_down():
    bad = []
    for path, module in _modules():
        if module.split(".")[1] in ("__init__", "__main__"):
            continue  # the root re-exports the public API; __main__ is the entry point
        bad += upward_imports(path.read_text(), module)
    assert not bad, "\n".join(bad)


def test_the_check_sees_violations():
    lazy_up = "def f():\n    from ..maps import runner\n"
    assert upward_imports(lazy_up, "racjax.model.urdf") == [
        "racjax.model.urdf:2 imports racjax.maps (layer 'maps' is above 'model')"
    ]
    assert upward_imports("from .. import __version__\n", "racjax.cli.main") == [
        "racjax.cli.main:1 imports racjax.__version__ from the root package"
    ]
    assert upward_imports("from ..rbd.kinematics import tip_position\n", "racjax.rac.modal") == []
    assert upward_imports("import racjax.cli\n", "racjax.batch.grid") != []


def module_names() -> set[str]:
    """Dotted names of every module of racjax (a package by its own name, not ``__init__``)."""
    names = set()
    for _, module in _modules():
        names.add(module.removesuffix(".__init__"))
    return names


def import_graph(sources: dict[str, str]) -> dict[str, set[str]]:
    """{module: the racjax modules it imports} from {dotted module name: source} (packages by
    their own name), function-level imports included. ``from .pkg import name`` counts as an
    import of ``pkg.name`` where that is a module of ``sources``, else of ``pkg``."""
    graph = {}
    for module, source in sources.items():
        is_package = any(m.startswith(module + ".") for m in sources)
        package = module.split(".") if is_package else module.split(".")[:-1]
        targets = set()
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package[: len(package) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for alias in node.names:
                    sub = f"{target}.{alias.name}"
                    targets.add(sub if sub in sources else target)
            elif isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
        graph[module] = {t for t in targets if t in sources and t != module}
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def test_no_import_cycles():
    """No two racjax modules import each other, directly or through others, counting imports
    inside functions (which hide a cycle from Python but not from a reader)."""
    sources = {m.removesuffix(".__init__"): path.read_text() for path, m in _modules()}
    assert set(sources) == module_names()
    cycles = import_cycles(import_graph(sources))
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_the_cycle_check_sees_cycles():
    lazy = {
        "racjax": "",
        "racjax.maps": "",
        "racjax.maps.store": "from .mapfile import write_layout\n",
        "racjax.maps.mapfile": "def f():\n    from .store import journal_view\n",
        "racjax.maps.job": "from . import mapfile\n",
    }
    assert import_cycles(import_graph(lazy)) == [["racjax.maps.mapfile", "racjax.maps.store"]]
    three = {
        "racjax": "",
        "racjax.a": "import racjax.b\n",
        "racjax.b": "from racjax import c\n",
        "racjax.c": "def g():\n    from .a import x\n",
    }
    assert import_cycles(import_graph(three)) == [["racjax.a", "racjax.b", "racjax.c"]]
    lazy["racjax.maps.mapfile"] = "import numpy\n"
    assert import_cycles(import_graph(lazy)) == []


def test_docs_use_no_tracker_language():
    """The docs describe the package, not the tracker it was built from ("the issue's targets",
    "issue 22"): no page speaks of issues."""
    import re

    docs = PACKAGE.parents[1] / "docs"
    pages = sorted(docs.rglob("*.md"))
    assert pages, docs
    hits = [
        f"{p.relative_to(docs)}:{n}"
        for p in pages
        for n, line in enumerate(p.read_text().splitlines(), 1)
        if re.search(r"\bissues?\b", line, re.IGNORECASE)
    ]
    assert not hits, hits
