"""The package's import graph and layout: stage packages in data-flow order, no cycle, no
stage importing a later one, imports at module top (lazy only for optional dependencies), one
import path per name (no re-exports inside the package), and every imported name exists.

The graph is read from the source with `ast`, so a cycle is found without importing anything;
imports inside functions are collected separately (they run late and cannot deadlock module
initialisation, but a stale one fails only when its function is called).
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import pathlib

import pytest

PKG = "skylight_jax"
ROOT = pathlib.Path(__file__).resolve().parents[1] / PKG


@dataclasses.dataclass(frozen=True)
class Import:
    source: str  # the importing module
    target: str  # the imported package module
    name: str | None  # the imported attribute (``from target import name``), or None
    lineno: int
    module_level: bool  # runs when `source` is imported (not inside a function body)


def _modules(root: pathlib.Path = ROOT) -> dict[str, pathlib.Path]:
    """Dotted module name -> source file, for every .py file of the package."""
    out = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(module: str, path: pathlib.Path, modules, pkg: str = PKG) -> list[Import]:
    """Every import of a package module in `path`, resolved to the package module it loads."""
    is_pkg = path.name == "__init__.py"
    package = module if is_pkg else module.rpartition(".")[0]
    found: list[Import] = []

    def add(target: str, name: str | None, node: ast.stmt, module_level: bool):
        if name is not None and f"{target}.{name}" in modules:
            target, name = f"{target}.{name}", None  # ``from pkg import submodule``
        if target in modules:
            found.append(Import(module, target, name, node.lineno, module_level))

    def visit(nodes, module_level: bool):
        for node in nodes:
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name == pkg or alias.name.startswith(pkg + "."):
                        add(alias.name, None, node, module_level)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[:len(base) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if target == pkg or target.startswith(pkg + "."):
                    for alias in node.names:
                        add(target, alias.name, node, module_level)
            elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
                visit(ast.iter_child_nodes(node), False)
            elif isinstance(node, ast.If) and _is_type_checking(node.test):
                visit(node.orelse, module_level)  # the body never runs
            else:
                visit(ast.iter_child_nodes(node), module_level)

    visit(ast.parse(path.read_text(), filename=str(path)).body, True)
    return found


def _all_imports() -> list[Import]:
    modules = _modules()
    return [imp for m, p in modules.items() for imp in _imports(m, p, modules)]


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component with a cycle (Tarjan), as a closed path
    ``[a, b, ..., a]``; self-imports count."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    comps: list[list[str]] = []

    def strong(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                comps.append(comp)

    for v in sorted(graph):
        if v not in index:
            strong(v)

    cycles = []
    for comp in comps:  # a shortest path back to the start, inside the component
        members, start = set(comp), min(comp)
        prev, frontier = {start: None}, [start]
        end = None
        while frontier and end is None:
            nxt = []
            for v in frontier:
                for w in sorted(graph.get(v, ())):
                    if w == start:
                        end = v
                        break
                    if w in members and w not in prev:
                        prev[w] = v
                        nxt.append(w)
                if end is not None:
                    break
            frontier = nxt
        path = [start]
        v = end
        while v is not None and v != start:
            path.append(v)
            v = prev[v]
        cycles.append([start, *reversed(path[1:]), start])
    return cycles


def test_cycle_finder_reports_cycles():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert find_cycles({"a": {"a"}}) == [["a", "a"]]
    assert find_cycles({"a": {"b", "c"}, "b": {"c"}, "c": set()}) == []


def test_sources_parse_and_graph_is_nonempty():
    imps = _all_imports()
    assert len(_modules()) > 10
    assert any(i.module_level for i in imps)


def test_no_cycle_among_module_level_imports():
    graph: dict[str, set[str]] = {m: set() for m in _modules()}
    where: dict[tuple[str, str], int] = {}
    for imp in _all_imports():
        if imp.module_level and imp.target != imp.source:
            graph[imp.source].add(imp.target)
            where.setdefault((imp.source, imp.target), imp.lineno)
    cycles = find_cycles(graph)
    report = ["  " + " -> ".join(c) + "   (" + ", ".join(
        f"{a.rpartition('.')[2]}.py:{where[a, b]}" for a, b in zip(c, c[1:], strict=False))
        + ")" for c in cycles]
    assert not cycles, "import cycles among module-level imports:\n" + "\n".join(report)


def test_cli_is_imported_by_no_module():
    users = sorted({f"{i.source} (line {i.lineno})" for i in _all_imports()
                    if i.target == f"{PKG}.cli" and i.source != f"{PKG}.cli"})
    assert not users, f"{PKG}.cli is the top of the graph; imported by {users}"


def test_every_imported_name_exists():
    """A lazy ``from skylight_jax.x import name`` inside a function fails only when called;
    check them all here."""
    missing = []
    for imp in _all_imports():
        if imp.name is None or imp.name == "*":
            continue
        mod = importlib.import_module(imp.target)
        if not hasattr(mod, imp.name):
            missing.append(f"{imp.source}:{imp.lineno} imports {imp.name} from {imp.target}")
    assert not missing, "\n".join(missing)


@pytest.mark.parametrize("source,expected", [
    ("from .b import f\n", [("p.b", "f")]),
    ("from . import b\n", [("p.b", None)]),
    ("from p import b, g\n", [("p.b", None), ("p", "g")]),
    ("def f():\n    import p.b\n", [("p.b", None)]),
])
def test_import_resolution(tmp_path, source, expected):
    pkg = tmp_path / "p"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("g = 1\n")
    (pkg / "b.py").write_text("def f(): pass\n")
    (pkg / "a.py").write_text(source + "if TYPE_CHECKING:\n    import p.b\n")
    got = _imports("p.a", pkg / "a.py", _modules(pkg), pkg="p")
    assert [(i.target, i.name) for i in got] == expected
    assert got[0].module_level == (not source.startswith("def"))


# The pipeline's stages in data-flow order: a module imports only from its own stage and
# earlier ones. The top-level namespace (the public facade) and the CLI sit above them all.
STAGES = ["core", "scene", "raycast", "sensing", "voxels", "localization", "terrain",
          "missions", "planning", "experiment", "studies"]
# Third-party modules that may be imported inside a function: optional extras, or heavy ones
# that only some commands need.
LAZY_OK = {"embreex", "matplotlib", "matplotlib.pyplot", "rasterio", "fast_tsp", "octomap",
           "tqdm.auto", "importlib.metadata", "jax.experimental.buffer_callback", "pyembree",
           "trimesh.ray.ray_pyembree", "scipy.sparse.csgraph", "scipy", "skfmm",
           "warp"}


def _stage(module: str) -> int | None:
    parts = module.split(".")
    if len(parts) < 2:
        return None  # the facade
    if parts[1] == "cli":
        return len(STAGES)
    return STAGES.index(parts[1])


def test_every_module_lives_in_a_stage_package():
    flat = [m for m in _modules() if m.count(".") == 1 and m != f"{PKG}.cli"
            and m.split(".")[1] not in STAGES]
    assert not flat, f"modules outside the stage packages: {flat}"
    assert sorted({m.split(".")[1] for m in _modules() if m.count(".") >= 1}) == sorted(
        [*STAGES, "cli"])


def test_no_stage_imports_a_later_stage():
    bad = []
    for imp in _all_imports():
        src, dst = _stage(imp.source), _stage(imp.target)
        if src is not None and dst is not None and dst > src:
            bad.append(f"{imp.source}:{imp.lineno} imports {imp.target}")
    assert not bad, "a stage imports a later one:\n" + "\n".join(bad)


def test_imports_at_module_top():
    """Package imports all run at import time; inside functions only optional dependencies."""
    bad = []
    for name, path in _modules().items():
        tree = ast.parse(path.read_text())
        top = set(map(id, tree.body))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Import | ast.ImportFrom) or id(node) in top:
                continue
            targets = ([node.module or ""] if isinstance(node, ast.ImportFrom)
                       else [a.name for a in node.names])
            for t in targets:
                if t == "__future__":
                    continue
                if t not in LAZY_OK:
                    bad.append(f"{name}:{node.lineno} imports {t} inside a function")
    assert not bad, "\n".join(bad)


def _defined_and_imported(path: pathlib.Path) -> tuple[set[str], set[str]]:
    tree = ast.parse(path.read_text())
    defined, imported = set(), set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            defined.add(node.name)
        elif isinstance(node, ast.Assign | ast.AnnAssign):
            for target in (node.targets if isinstance(node, ast.Assign) else [node.target]):
                defined.update(n.id for n in ast.walk(target) if isinstance(n, ast.Name))
        elif isinstance(node, ast.Import | ast.ImportFrom):
            imported.update((a.asname or a.name).split(".")[0] for a in node.names)
    return defined, imported


def test_stage_package_inits_hold_only_a_docstring():
    for name, path in _modules().items():
        if path.name == "__init__.py" and name != PKG:
            body = ast.parse(path.read_text()).body
            assert len(body) == 1 and isinstance(body[0], ast.Expr), name


def _python_sources():
    top = ROOT.parent
    for folder in (PKG, "tests", "experiments"):
        yield from sorted((top / folder).rglob("*.py"))


def test_one_import_path_per_name():
    """Every ``from skylight_jax.x import name`` names the module that defines `name` (or a
    submodule); no module's ``__all__`` lists a name it only imports. The top-level namespace
    is the one deliberate facade and is not a source of imports inside the package."""
    modules = _modules()
    table = {m: _defined_and_imported(p) for m, p in modules.items()}
    bad = []
    for m, (_defined, imported) in table.items():
        tree = ast.parse(modules[m].read_text())
        for node in tree.body:
            if isinstance(node, ast.Assign) and any(
                    isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
                names = {e.value for e in node.value.elts}
                if m != PKG and names & imported:
                    bad.append(f"{m}.__all__ re-exports {sorted(names & imported)}")
    for path in _python_sources():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if not (isinstance(node, ast.ImportFrom) and node.module
                    and node.module.startswith(PKG + ".")):
                continue
            defined, _ = table.get(node.module, (None, None))
            if defined is None:
                continue
            for a in node.names:
                if f"{node.module}.{a.name}" not in modules and a.name not in defined:
                    bad.append(f"{path.relative_to(ROOT.parent)}:{node.lineno} imports "
                               f"{a.name} from {node.module}, which does not define it")
    in_pkg = [i for i in _all_imports() if i.target == PKG and i.source != PKG]
    bad += [f"{i.source}:{i.lineno} imports from the facade" for i in in_pkg]
    assert not bad, "\n".join(bad)
