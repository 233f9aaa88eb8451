"""No import cycles between the package's modules, whether the import is at module level or inside a function.

Every module of ``worldagen_rl`` is parsed (not imported) with :mod:`ast`;
each ``import`` / ``from ... import`` anywhere in it (module level, inside a
function or a class) that names a module of the package is an edge, after
resolving relative imports and ``from pkg import name`` where ``name`` is a
submodule. Importing ``a.b.c`` also runs the ``__init__`` of ``a`` and
``a.b``, so those are edges too, except a module's own parent packages (they
are already being imported when it runs). A cycle is a strongly connected
component of more than one module.

A cycle inside functions does not fail at import, but it is the same knot in
the design: the two modules cannot be understood, tested or moved apart. The
same holds one level up: the package's top-level parts (``envs``, ``models``,
``policy``, ``train``...) must not import each other in a loop either, even
where no two modules do.
"""

from __future__ import annotations

import ast
import textwrap
from pathlib import Path

import worldagen_rl

PACKAGE = Path(worldagen_rl.__file__).parent


def module_names(root: Path) -> dict[str, Path]:
    """``{dotted name: file}`` of every module of the package at ``root`` (``__init__`` names its package)."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def imported_modules(path: Path, name: str, modules: dict[str, Path]) -> set[str]:
    """The package's modules that the file ``path`` (module ``name``) imports, anywhere in it."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def add(target: str) -> None:
        # the module itself, or the longest prefix that is one (an attribute of a module: the module);
        # and the packages above it, whose __init__ runs first
        parts = target.split(".")
        for end in range(len(parts), 0, -1):
            candidate = ".".join(parts[:end])
            if candidate in modules:
                found.add(candidate)
                for up in range(1, end):
                    found.add(".".join(parts[:up]))
                return

    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            add(source)
            for alias in node.names:
                if f"{source}.{alias.name}" in modules:  # from pkg import submodule
                    add(f"{source}.{alias.name}")
    # a module's own parent packages are being imported already when it runs
    return {m for m in found if m in modules and m != name and not name.startswith(m + ".")}


def import_graph(root: Path) -> dict[str, set[str]]:
    modules = module_names(root)
    return {name: imported_modules(path, name, modules) for name, path in modules.items()}


def part_graph(root: Path) -> dict[str, set[str]]:
    """The imports between the package's top-level parts (``envs``, ``models``, ``policy``, ``io``...).

    A module stands for the part it lies in (``pkg.envs.shifts`` is ``envs``); an
    import inside one part is no edge. Parts that import each other, at module
    level or inside a function, are one knot even where no two modules are.
    """
    def part(name: str) -> str:
        return name.split(".")[1] if "." in name else name

    parts: dict[str, set[str]] = {}
    for name, imported in import_graph(root).items():
        if "." not in name:  # the package's own __init__
            continue
        parts.setdefault(part(name), set()).update(part(m) for m in imported if "." in m and part(m) != part(name))
    return parts


def import_cycles(root: Path) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative), sorted."""
    return strongly_connected(import_graph(root))


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node of ``graph`` (Tarjan's algorithm, iterative), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, edges = work[-1]
            for nxt in edges:
                if nxt not in index:
                    index[nxt] = low[nxt] = len(index)
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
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
                        cycles.append(sorted(component))
    return sorted(cycles)


def describe(cycles: list[list[str]], root: Path) -> str:
    """One line per cycle: its modules, and each one's imports inside the cycle."""
    graph = import_graph(root)
    lines = []
    for component in cycles:
        inside = set(component)
        edges = "; ".join(f"{m} -> {', '.join(sorted(graph[m] & inside))}" for m in component)
        lines.append(f"cycle of {len(component)} modules: {edges}")
    return "\n".join(lines)


def test_the_package_has_no_import_cycle():
    graph = import_graph(PACKAGE)
    assert len(graph) > 50 and "worldagen_rl.envs.runtime" in graph  # the whole package was read
    assert "worldagen_rl.envs.runtime" in graph["worldagen_rl.data.collect"]  # and its imports
    cycles = import_cycles(PACKAGE)
    assert not cycles, "import cycles in worldagen_rl:\n" + describe(cycles, PACKAGE)


def test_the_packages_parts_form_no_loop():
    """Floors that only point down: no two top-level parts import each other, even through functions."""
    parts = part_graph(PACKAGE)
    assert {"envs", "models", "data", "transforms", "policy", "train", "ttt", "io"} <= set(parts)
    assert "envs" in parts["data"]  # the collection's experts: the edges were read
    loops = strongly_connected(parts)
    assert not loops, "the package's parts form loops: " + "; ".join(
        ", ".join(f"{p} -> {sorted(parts[p] & set(loop))}" for p in loop) for loop in loops)


#: the package's floors, bottom up: a part imports only its own floor and those under it
FLOORS: list[set[str]] = [
    # the leaves; _lazy is the lazy loader of models/__init__.py, which goes with it (issue 33)
    {"keys", "errors", "io", "hub", "_lazy"},
    {"envs", "models"},
    {"data", "objectives", "recipe"},
    {"transforms"},  # reads data's statistics and models' actor
    {"policy"},
    {"acting"},
    {"train", "ttt"},
    {"app", "cli", "__main__"},  # the application: the jobs and studies that chain the floors below, the verbs
]
#: parts of one floor that must not import each other
SIBLINGS: list[set[str]] = [{"train", "ttt"}]
#: today's arrows that break the floors, each with the issue that removes it: none is left
ALLOWED: set[tuple[str, str]] = set()


def _part(name: str) -> str:
    return name.split(".")[1] if "." in name else name


def floor_violations(root: Path, floors: list[set[str]], siblings: list[set[str]] = (),
                     allowed: set[tuple[str, str]] = frozenset()) -> list[str]:
    """Each import (module level or inside a function) from a part to a part on a higher floor, or to its sibling,
    as ``"module -> module (part, floor i -> part, floor j)"``; and each part that is on no floor."""
    floor_of = {part: i for i, floor in enumerate(floors) for part in floor}
    graph = import_graph(root)
    out = sorted({f"{_part(m)}: on no floor of FLOORS" for m in graph if "." in m and _part(m) not in floor_of})
    for name, imported in sorted(graph.items()):
        if "." not in name or _part(name) not in floor_of:
            continue
        here = _part(name)
        for target in sorted(t for t in imported if "." in t):
            there = _part(target)
            if there == here or there not in floor_of or (here, there) in allowed:
                continue
            up = floor_of[there] > floor_of[here]
            across = any({here, there} <= group for group in siblings)
            if up or across:
                out.append(f"{name} -> {target} ({here}, floor {floor_of[here]} -> {there}, floor {floor_of[there]}"
                           f"{', its sibling' if across else ''})")
    return out


def test_the_packages_parts_import_only_their_floor_and_those_under_it():
    """Floors: no import points up, train and ttt (siblings) never import each other."""
    parts = part_graph(PACKAGE)
    assert {"acting", "train", "ttt", "policy", "app", "cli"} <= set(parts)
    assert "acting" in parts["ttt"] and "acting" in parts["train"] and "train" in parts["app"]  # the edges were read
    bad = floor_violations(PACKAGE, FLOORS, SIBLINGS, ALLOWED)
    assert not bad, "imports that break the floors (docs/architecture.md):\n" + "\n".join(bad)
    stale = {(a, b) for a, b in ALLOWED if b not in parts.get(a, set())}
    assert not stale, f"allowed arrows that no import makes any more (drop them from ALLOWED): {sorted(stale)}"


def _write(root: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        file = root / rel
        file.parent.mkdir(parents=True, exist_ok=True)
        file.write_text(textwrap.dedent(text))
    return root / "pkg"


def test_the_checker_finds_a_cycle_at_module_level_and_one_inside_a_function(tmp_path):
    root = _write(tmp_path, {
        "pkg/__init__.py": "",
        # module level, relative on one side: a -> b -> a
        "pkg/a.py": "from . import b\n",
        "pkg/b.py": "import pkg.a\n",
        # inside a function, through a subpackage's submodule: c -> sub.d -> c
        "pkg/c.py": "def f():\n    from pkg.sub import d\n    return d\n",
        "pkg/sub/__init__.py": "",
        "pkg/sub/d.py": "class D:\n    def g(self):\n        from ..c import f\n        return f\n",
        # no cycle: e imports f's attribute, f imports nothing of the package
        "pkg/e.py": "from pkg.f import VALUE\n",
        "pkg/f.py": "VALUE = 1\n",
    })
    cycles = import_cycles(root)
    assert cycles == [["pkg.a", "pkg.b"], ["pkg.c", "pkg.sub.d"]]
    message = describe(cycles, root)
    assert "pkg.a -> pkg.b; pkg.b -> pkg.a" in message and "pkg.c -> pkg.sub.d" in message


def test_the_checker_follows_a_package_init_to_its_imports(tmp_path):
    # x imports pkg.sub.y, which runs pkg/sub/__init__.py, which imports x: a cycle through the __init__
    root = _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/x.py": "from pkg.sub.y import Y\n",
        "pkg/sub/__init__.py": "from pkg.x import *\n",
        "pkg/sub/y.py": "Y = 1\n",
    })
    assert import_cycles(root) == [["pkg.sub", "pkg.x"]]


def test_parts_that_import_each_other_through_functions_are_one_loop(tmp_path):
    # no two modules import each other, but part a imports part b and part b imports part a inside a function
    root = _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a/__init__.py": "",
        "pkg/a/x.py": "from pkg.b.y import Y\n",
        "pkg/a/w.py": "W = 1\n",
        "pkg/b/__init__.py": "",
        "pkg/b/y.py": "Y = 1\n",
        "pkg/b/z.py": "def f():\n    from pkg.a.w import W\n    return W\n",
        "pkg/c.py": "from pkg.a.w import W\n",
    })
    assert import_cycles(root) == []
    assert strongly_connected(part_graph(root)) == [["a", "b"]]


def test_the_floor_check_finds_an_upward_import_inside_a_function_a_sibling_and_a_part_on_no_floor(tmp_path):
    root = _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/low.py": "def f():\n    from pkg.high.x import X\n    return X\n",  # up, inside a function
        "pkg/high/__init__.py": "",
        "pkg/high/x.py": "from pkg import low\nX = 1\n",  # down: fine
        "pkg/left/__init__.py": "",
        "pkg/left/a.py": "from pkg.right.b import B\n",  # to its sibling
        "pkg/right/__init__.py": "",
        "pkg/right/b.py": "from pkg.low import f\nB = 1\n",
        "pkg/stray.py": "",
    })
    floors = [{"low"}, {"left", "right"}, {"high"}]
    assert floor_violations(root, floors, [{"left", "right"}]) == [
        "stray: on no floor of FLOORS",
        "pkg.left.a -> pkg.right (left, floor 1 -> right, floor 1, its sibling)",
        "pkg.left.a -> pkg.right.b (left, floor 1 -> right, floor 1, its sibling)",
        "pkg.low -> pkg.high (low, floor 0 -> high, floor 2)",
        "pkg.low -> pkg.high.x (low, floor 0 -> high, floor 2)",
    ]
    # an allowed arrow is left out, and only that one
    assert floor_violations(root, floors + [{"stray"}], [{"left", "right"}], {("low", "high")}) == [
        "pkg.left.a -> pkg.right (left, floor 1 -> right, floor 1, its sibling)",
        "pkg.left.a -> pkg.right.b (left, floor 1 -> right, floor 1, its sibling)",
    ]
