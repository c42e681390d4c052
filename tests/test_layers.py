"""The package's import layers hold: no import circle, and no module imports one from a higher layer.

Read from the source with ``ast`` (nothing is imported): every ``import``/``from ... import`` of a
``marl_lookahead`` module counts, at module level or inside a function, except those under
``if TYPE_CHECKING:`` (annotations only, never executed).
"""

from __future__ import annotations

import ast
from pathlib import Path

import marl_lookahead

PACKAGE = Path(marl_lookahead.__file__).parent

# Lowest first. A module may import its own layer and the layers below it, never one above. The
# package root ("", ``marl_lookahead/__init__.py``) sits with envs: it imports the env functions and
# reaches the training names only lazily, on first use (``__getattr__``).
LAYERS: list[tuple[str, ...]] = [
    ("validation", "optional", "plotting"),
    ("", "envs", "checkpoint"),
    ("model",),
    ("algos",),
    ("video", "figure3", "pretrained"),
    ("run_folder", "run_checks", "run_config", "runs"),
    ("sweep_spec", "sweep_summary", "sweep", "demo"),
    ("cli", "cli_errors"),
    ("__main__",),
]


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def imported_modules(path: Path, modules: set[str]) -> set[str]:
    """The package modules that ``path`` imports at run time (a ``from a import b`` of a submodule
    ``a.b`` counts as importing ``a.b``)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names if alias.name.split(".")[0] == "marl_lookahead")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            if source.split(".")[0] == "marl_lookahead":
                for alias in node.names:
                    submodule = f"{source}.{alias.name}"
                    found.add(submodule if submodule in modules else source)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(), filename=str(path)))
    return {module for module in found if module in modules and module != name}


def import_graph() -> dict[str, set[str]]:
    paths = sorted(PACKAGE.rglob("*.py"))
    modules = {module_name(path) for path in paths}
    return {module_name(path): imported_modules(path, modules) for path in paths}


def layer(module: str) -> int:
    parts = module.split(".")
    top = parts[1] if len(parts) > 1 else ""
    for index, names in enumerate(LAYERS):
        if top in names:
            return index
    raise AssertionError(f"{module} is in no layer of LAYERS: add its top-level name to one")


def test_every_module_has_a_layer() -> None:
    for module in import_graph():
        layer(module)


def test_no_module_imports_a_higher_layer() -> None:
    upward = [
        f"{module} (layer {layer(module)}) imports {target} (layer {layer(target)})"
        for module, targets in import_graph().items()
        for target in sorted(targets)
        if layer(target) > layer(module)
    ]
    assert not upward, "imports that run up a layer:\n" + "\n".join(upward)


def test_no_import_circle() -> None:
    graph = import_graph()
    # Tarjan's strongly connected components: a component of more than one module is a circle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles: list[list[str]] = []

    def connect(module: str) -> None:
        index[module] = low[module] = len(index)
        stack.append(module)
        on_stack.add(module)
        for target in graph[module]:
            if target not in index:
                connect(target)
                low[module] = min(low[module], low[target])
            elif target in on_stack:
                low[module] = min(low[module], index[target])
        if low[module] == index[module]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == module:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for module in graph:
        if module not in index:
            connect(module)
    assert not circles, f"import circles: {circles}"


def test_the_graph_reads_imports() -> None:
    """The checks are not vacuous: function-level and ``from a import b`` imports are edges."""
    graph = import_graph()
    assert "marl_lookahead.envs.vector" in graph["marl_lookahead.algos.trainer"]
    assert "marl_lookahead.optional" in graph["marl_lookahead.envs.ray_vector"]  # inside a function
    assert "marl_lookahead.runs" in graph["marl_lookahead.sweep"]  # from marl_lookahead import runs
    assert layer("marl_lookahead.cli") > layer("marl_lookahead.runs") > layer("marl_lookahead.envs.vector")
