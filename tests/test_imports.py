"""The import graph of occjax/ has no cycle (lower modules never import higher ones).

Every ``import`` / ``from ... import`` of an occjax module anywhere in a module's source counts,
inside functions and ``if TYPE_CHECKING:`` blocks too: a deferred import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "occjax"


def module_name(path: Path, package: Path = PACKAGE) -> str:
    """``occjax.sub.mod`` of ``package/sub/mod.py`` (``occjax.sub`` of its ``__init__.py``)."""
    parts = path.relative_to(package.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _module_of(target: str, modules: set[str]) -> str | None:
    """The longest prefix of the dotted ``target`` that is a module of the package."""
    parts = target.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in modules:
            return ".".join(parts[:k])
    return None


def imported_modules(path: Path, modules: set[str], package_dir: Path = PACKAGE) -> set[str]:
    """The occjax modules the file at ``path`` imports: ``import a.b`` gives ``a.b``; ``from a
    import b`` gives ``a.b`` where that is a module, else ``a`` (a name defined in ``a``). The
    parent packages a dotted import runs on the way are not counted."""
    name = module_name(path, package_dir)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: level 1 is the file's own package
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                       for a in node.names]
        else:
            continue
        for target in targets:
            module = _module_of(target, modules)
            if module is not None and module != name:
                found.add(module)
    return found


def import_graph() -> dict[str, set[str]]:
    files = sorted(PACKAGE.rglob("*.py"))
    modules = {module_name(p) for p in files}
    return {module_name(p): imported_modules(p, modules) for p in files}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (a list of modules, the first repeated at the end) per strongly connected
    component of more than one module (Tarjan), found by a path search inside it."""
    index, low, stack, on_stack, components = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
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
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)

    def path_back(start, members):
        """The shortest path start -> ... -> start inside ``members`` (breadth-first)."""
        frontier, parent = [start], {start: None}
        while frontier:
            nxt = []
            for v in frontier:
                for w in sorted(graph[v] & members):
                    if w == start:
                        chain = [v]
                        while parent[chain[-1]] is not None:
                            chain.append(parent[chain[-1]])
                        return [*reversed(chain), start]
                    if w not in parent:
                        parent[w] = v
                        nxt.append(w)
            frontier = nxt
        raise AssertionError(f"no cycle through {start}")

    return [path_back(c[0], set(c)) for c in components]


def test_cycle_finder_on_a_hand_made_graph():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"f"}, "f": {"e"}}
    assert sorted(cycles(graph)) == [["a", "b", "c", "a"], ["e", "f", "e"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_import_graph_reads_deferred_and_relative_imports(tmp_path):
    package = tmp_path / "occjax"
    (package / "sub").mkdir(parents=True)
    modules = {"occjax", "occjax.x", "occjax.y", "occjax.sub", "occjax.sub.z", "occjax.sub.w"}
    (package / "mod.py").write_text("def f():\n    from occjax.y import thing\n"
                                    "    import occjax.sub.z\nfrom occjax import x\nimport numpy\n")
    assert imported_modules(package / "mod.py", modules, package) == {
        "occjax.y", "occjax.sub.z", "occjax.x"}
    (package / "sub" / "w.py").write_text("from . import z\nfrom ..x import f\nfrom .. import y\n"
                                          "from occjax import VERSION\n")
    assert imported_modules(package / "sub" / "w.py", modules, package) == {
        "occjax.sub.z", "occjax.x", "occjax.y", "occjax"}


def test_import_graph_is_acyclic():
    graph = import_graph()
    assert "occjax.frame" in graph and "occjax.ground" in graph["occjax.frame"]
    found = cycles(graph)
    assert not found, "import cycles in occjax/:\n" + "\n".join(" -> ".join(c) for c in found)
