"""The import graph of src/gcs_formation and sitl/: no circles, and sitl/ stands alone.

Read from the source with ``ast`` (nothing is imported): every ``import`` and ``from ... import``
at module level and inside functions and classes counts, since a function-level import that
closes a circle only moves it to run time. Imports in an ``if TYPE_CHECKING:`` block do not
count for those circles (type checkers read them, the interpreter never does); a circle that
they close is allowed only where ``TYPING_ONLY_CIRCLES`` lists it. An edge goes to
the module named, or to the submodule when ``from package import name`` names one; the implicit
import of a parent package is not an edge (every submodule would otherwise close a circle with
an ``__init__`` that re-exports it).
"""

from __future__ import annotations

import ast
import inspect
import itertools
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TREES = {"gcs_formation": ROOT / "src" / "gcs_formation", "sitl": ROOT / "sitl"}


def _modules(trees: dict[str, Path] = TREES) -> dict[str, Path]:
    """Dotted name -> file, for every module of ``trees`` (top-level package name -> its folder;
    a package is its ``__init__``)."""
    found: dict[str, Path] = {}
    for top, base in trees.items():
        for path in sorted(base.rglob("*.py")):
            parts = [top, *path.relative_to(base).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST, *, with_typing: bool) -> list[tuple[ast.Import | ast.ImportFrom, int]]:
    """Every import statement in ``tree`` with its line; those under ``if TYPE_CHECKING:`` too
    when ``with_typing``."""
    out: list[tuple[ast.Import | ast.ImportFrom, int]] = []

    def walk(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test) and not with_typing:
            for child in node.orelse:
                walk(child)
            return
        if isinstance(node, ast.Import | ast.ImportFrom):
            out.append((node, node.lineno))
        for child in ast.iter_child_nodes(node):
            walk(child)

    walk(tree)
    return out


def _targets(module: str, path: Path, node: ast.Import | ast.ImportFrom, known: dict[str, Path]) -> list[str]:
    """The modules among ``known`` that ``node`` (in ``module``) imports."""
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    else:
        base = node.module or ""
        if node.level:
            package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
            package = package[: len(package) - (node.level - 1)]
            base = ".".join([*package, base]) if base else ".".join(package)
        # `from package import name`: the submodule when there is one, else the package itself.
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
    targets: list[str] = []
    for name in names:
        # `import a.b.c` binds a but loads a.b.c: the longest known prefix is the module.
        parts = name.split(".")
        while parts and ".".join(parts) not in known:
            parts.pop()
        if parts and ".".join(parts) != module and ".".join(parts) not in targets:
            targets.append(".".join(parts))
    return targets


def import_graph(trees: dict[str, Path] = TREES, *, with_typing: bool = False) -> dict[str, dict[str, int]]:
    """module -> {imported module of ``trees``: line of the first such import}."""
    known = _modules(trees)
    graph: dict[str, dict[str, int]] = {}
    for module, path in known.items():
        edges: dict[str, int] = {}
        for node, line in _imports(ast.parse(path.read_text(), str(path)), with_typing=with_typing):
            for target in _targets(module, path, node, known):
                edges.setdefault(target, line)
        graph[module] = edges
    return graph


def cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """One circle per strongly connected component of more than one module (Tarjan), each as
    the modules in import order, the first repeated at the end."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                connect(w)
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
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            connect(v)

    found = []
    for component in sorted(components):
        members = set(component)
        # The shortest way back to the component's first module (breadth-first inside it).
        start = component[0]
        previous: dict[str, str] = {}
        frontier = [start]
        while frontier and start not in previous:
            following = []
            for v in frontier:
                for w in sorted(graph[v]):
                    if w in members and w not in previous:
                        previous[w] = v
                        following.append(w)
            frontier = following
        path = [start]
        while previous[path[-1]] != start:
            path.append(previous[path[-1]])
        found.append([start, *reversed(path[1:]), start])
    return found


def _describe(circle: list[str], graph: dict[str, dict[str, int]], known: dict[str, Path]) -> str:
    steps = [
        f"{a} ({known[a].relative_to(ROOT)}:{graph[a][b]}) -> {b}" for a, b in itertools.pairwise(circle)
    ]
    return "import circle: " + " -> ".join(circle) + "\n    " + "\n    ".join(steps)


def test_the_graph_sees_the_imports_it_should(tmp_path):
    # The reader itself, on a package of its own: module-level, function-level and relative
    # imports and `from package import submodule` are edges; an `if TYPE_CHECKING:` block is
    # not, unless asked for; a module outside the trees is no edge.
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    files = {
        "__init__.py": "from .a import A\n",
        "a.py": "import os\nfrom pkg.b import B\n",
        "b.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg.a import A\nelse:\n"
        "    import pkg.sub.d\n",
        "c.py": "def f():\n    from pkg import a, sub\n",
        "sub/__init__.py": "",
        "sub/d.py": "from .. import c\nfrom . import e\n",
        "sub/e.py": "",
    }
    for name, text in files.items():
        (pkg / name).write_text(text)
    trees = {"pkg": pkg}
    assert import_graph(trees) == {
        "pkg": {"pkg.a": 1},
        "pkg.a": {"pkg.b": 2},
        "pkg.b": {"pkg.sub.d": 5},
        "pkg.c": {"pkg.a": 2, "pkg.sub": 2},
        "pkg.sub": {},
        "pkg.sub.d": {"pkg.c": 1, "pkg.sub.e": 2},
        "pkg.sub.e": {},
    }
    assert import_graph(trees, with_typing=True)["pkg.b"] == {"pkg.a": 3, "pkg.sub.d": 5}
    assert cycles(import_graph(trees)) == [["pkg.a", "pkg.b", "pkg.sub.d", "pkg.c", "pkg.a"]]
    # And on the real trees.
    assert "gcs_formation.vehicles.flavours" in import_graph()["gcs_formation.vehicles.vehicle"]


def test_a_circle_is_found_and_named():
    graph = {"a": {"b": 1}, "b": {"c": 2}, "c": {"a": 3, "d": 4}, "d": {}, "e": {"e": 5}}
    assert cycles(graph) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b": 1}, "b": {}}) == []


def test_no_import_circles():
    graph = import_graph()
    found = cycles(graph)
    assert not found, "\n".join(_describe(c, graph, _modules()) for c in found)


# Circles closed only by an `if TYPE_CHECKING:` import, and kept that way on purpose: the
# emulator's autopilot builds its replies in sitl/telemetry.py, which names Autopilot in its
# type hints only. Any other, e.g. a flavour naming the Vehicle it drives, is a layer turned
# round: name what the lower module uses in a Protocol of its own (vehicles/interface.py).
TYPING_ONLY_CIRCLES = [{"sitl.autopilot", "sitl.telemetry"}]


def test_no_other_circles_through_type_hints():
    graph = import_graph(with_typing=True)
    found = [c for c in cycles(graph) if set(c) not in TYPING_ONLY_CIRCLES]
    assert not found, "\n".join(_describe(c, graph, _modules()) for c in found)


def test_sitl_never_imports_gcs_formation():
    # MAVLink is the only contract between the emulator and the station (sitl/__init__.py):
    # not even a typing-only import.
    offending = []
    for module, path in _modules().items():
        if module.split(".")[0] != "sitl":
            continue
        for node, line in _imports(ast.parse(path.read_text(), str(path)), with_typing=True):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                names = [] if node.level else [node.module or ""]
            offending += [
                f"{path.relative_to(ROOT)}:{line} imports {n}"
                for n in names
                if n.split(".")[0] == "gcs_formation"
            ]
    assert not offending, "\n".join(offending)


def test_vehicle_offers_what_the_flavours_call():
    # flavours.py types its vehicle as interface.FlavourVehicle (a Protocol, so that it need not
    # import vehicle.py): Vehicle must have each of its members, with the same signature.
    from gcs_formation.vehicles.interface import FlavourVehicle
    from gcs_formation.vehicles.vehicle import Vehicle

    init = next(
        n for n in ast.parse(inspect.getsource(Vehicle)).body[0].body if getattr(n, "name", "") == "__init__"
    )
    instance_attrs = {
        t.attr
        for n in ast.walk(init)
        for t in (
            n.targets if isinstance(n, ast.Assign) else [n.target] if isinstance(n, ast.AnnAssign) else []
        )
        if isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name) and t.value.id == "self"
    }
    for name in FlavourVehicle.__annotations__:
        assert name in instance_attrs, f"Vehicle sets no {name}"
    members = {
        n
        for n, v in vars(FlavourVehicle).items()
        if not n.startswith("_") and (callable(v) or isinstance(v, property))
    }
    assert members >= {"armed", "command_long", "stream_setpoints"}
    for name in sorted(members):
        ours, theirs = getattr(Vehicle, name, None), vars(FlavourVehicle)[name]
        assert ours is not None, f"Vehicle has no {name}"
        if isinstance(theirs, property):
            assert isinstance(ours, property), f"Vehicle.{name} is not a property"
        else:
            assert inspect.iscoroutinefunction(ours) == inspect.iscoroutinefunction(theirs), name
            assert inspect.signature(ours) == inspect.signature(theirs), name
