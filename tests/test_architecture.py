"""The package's structure: no import circle between its modules, and no module reading
another module's private names (``x._name`` where ``x`` is not the module's own object).

Both read the sources (``ast``), module-level and function-level imports alike, so a circle
dodged by a late import counts.  ``from package import name`` is an edge to the submodule
``package.name`` when there is one, else to ``package`` itself; a package's ``__init__``
executing on the way to its submodule is not an edge (it imports only what it re-exports).
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "formation_env"
PACKAGE = "formation_env"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def _resolve(module: str, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.split(".")
    if not MODULES[module].name == "__init__.py":
        base = base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports(module: str) -> set:
    """The formation_env modules ``module`` imports, anywhere in its source."""
    tree = ast.parse(MODULES[module].read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            source = _resolve(module, node)
            names = [f"{source}.{a.name}" if f"{source}.{a.name}" in MODULES else source
                     for a in node.names]
        else:
            continue
        for name in names:
            while name and name not in MODULES:  # import a.b.c -> the longest module
                name = name.rpartition(".")[0]
            if name.startswith(PACKAGE) and name != PACKAGE and name != module:
                out.add(name)
    return out


def cycles():
    """Every import circle, each once, as the list of its modules."""
    graph = {m: imports(m) for m in MODULES}
    found, state = [], {}

    def visit(m, path):
        state[m] = "open"
        path.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == "open":
                found.append(path[path.index(n):] + [n])
            elif n not in state:
                visit(n, path)
        path.pop()
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    return found


def test_the_import_graph_is_read():
    assert "formation_env.core.simulation" in imports("formation_env.envs.parallel")
    assert "formation_env.core.control" in imports("formation_env.core.simulation")
    # a function-level import counts
    assert "formation_env.envs.parallel" in imports("formation_env.wrappers.centralized")


def test_no_import_circle():
    assert cycles() == []


NAMED_TUPLE_API = {"_fields", "_replace", "_asdict", "_make", "_field_defaults"}


def _defined(tree):
    """The private names a module defines: functions, classes, attributes it assigns."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            names.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.arg):
            names.add(node.arg)
    return {n for n in names if n.startswith("_") and not n.startswith("__")}


TREES = {m: ast.parse(p.read_text()) for m, p in MODULES.items()}
DEFINED = {m: _defined(t) for m, t in TREES.items()}


def private_reads(module: str):
    """``x._name`` in ``module`` (``x`` not ``self`` or ``cls`` itself) where ``x`` is a
    formation_env module or object it imported, or where ``_name`` is another formation_env
    module's and not this one's (an object of that module handed in)."""
    tree = TREES[module]
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.asname or a.name.partition(".")[0] for a in node.names
                         if a.name.startswith(PACKAGE)}
        elif isinstance(node, ast.ImportFrom) and _resolve(module, node).startswith(PACKAGE):
            imported |= {a.asname or a.name for a in node.names}
    others = set().union(*(d for m, d in DEFINED.items() if m != module))
    found = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and node.attr.startswith("_")
                and not node.attr.startswith("__") and node.attr not in NAMED_TUPLE_API):
            continue
        if isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
            continue  # the object's own (self.sim._x is not)
        base = node.value
        while isinstance(base, ast.Attribute):
            base = base.value
        root = base.id if isinstance(base, ast.Name) else None
        if root in imported or (node.attr in others and node.attr not in DEFINED[module]):
            found.append(f"{module}:{node.lineno}: {ast.unparse(node)}")
    return found


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_module_reads_another_modules_private_names(module):
    assert private_reads(module) == []
