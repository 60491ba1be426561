"""The code's layout: one sub-package per concept, no import cycles between the project's
modules (counting imports made inside functions too), no module over 600 lines."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dip_core", "labeler")
MAX_LINES = 600
SUBPACKAGES = ("cli", "data", "encoding", "envs", "learner", "reward", "run", "store")
"""dip_core's concepts, each a sub-package that says in its docstring what it owns."""
TOP_LEVEL = ("__init__", "registration", "task", "validation", "versioned")
"""The few modules every concept shares, which stay at dip_core's top level."""


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = path
    return mods


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """Nodes under ``if TYPE_CHECKING:`` (imports for annotations, never run)."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skip.update(id(sub) for sub in ast.walk(node))
    return skip


def _import_graph(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> project modules it imports, anywhere in it (an import inside a function is a
    dependency too, made later), but not under ``if TYPE_CHECKING``."""
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        tree = ast.parse(path.read_text())
        skip = _type_checking_nodes(tree)
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join([*parts, base] if base else parts)
                targets = [base, *(f"{base}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            for target in targets:
                while target and target not in mods:  # a name inside a module: the module
                    target = target.rpartition(".")[0]
                if target and target != name:
                    graph[name].add(target)
    return graph


def test_no_import_cycles() -> None:
    graph = _import_graph(_modules())
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append([*path[path.index(nxt) :], nxt])
            elif nxt not in state:
                visit(nxt, [*path, nxt])
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert cycles == [], [" -> ".join(c) for c in cycles]


def test_a_function_level_import_cycle_is_found(tmp_path) -> None:
    """The graph sees an import made inside a function (the kind that hides a cycle)."""
    (tmp_path / "a.py").write_text("import b\n")
    (tmp_path / "b.py").write_text("def f():\n    from a import x\n")
    graph = _import_graph({"a": tmp_path / "a.py", "b": tmp_path / "b.py"})
    assert graph == {"a": {"b"}, "b": {"a"}}


def test_dip_core_is_one_sub_package_per_concept() -> None:
    core = ROOT / "dip_core"
    flat = sorted(p.stem for p in core.glob("*.py"))
    assert flat == sorted(TOP_LEVEL), (
        f"modules to move into a sub-package: {set(flat) - set(TOP_LEVEL)}"
    )
    packages = sorted(p.name for p in core.iterdir() if (p / "__init__.py").is_file())
    assert packages == sorted(SUBPACKAGES)
    for name in SUBPACKAGES:
        doc = ast.get_docstring(ast.parse((core / name / "__init__.py").read_text()))
        assert doc and len(doc.split()) >= 8, f"dip_core/{name}/__init__.py: say what it owns"


def test_no_module_over_600_lines() -> None:
    long = {
        str(p.relative_to(ROOT)): n
        for p in _modules().values()
        if (n := len(p.read_text().splitlines())) > MAX_LINES
    }
    assert long == {}, f"split these modules: {long}"
