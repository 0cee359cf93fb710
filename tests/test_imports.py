"""The package's modules import one another without a cycle (the imports a module runs when it is
imported: at module level, under ``if``/``try``/``with`` and in class bodies, those under ``if
TYPE_CHECKING:`` included; imports inside functions are the allowed way to reach upward)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Source folders and the package each is installed as (pyproject's package-dir).
PACKAGES = {
    "dran_lightning": "dran_lightning",
    "datamodules": "dran_lightning.datamodules",
    "callbacks": "dran_lightning.callbacks",
}


def _modules(root: Path = ROOT, packages: dict[str, str] = PACKAGES) -> dict[str, Path]:
    """Dotted module name -> source file of every ``.py`` under the ``packages``' folders."""
    modules = {}
    for folder, package in packages.items():
        for path in (root / folder).rglob("*.py"):
            parts = [package, *path.relative_to(root / folder).with_suffix("").parts]
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _statements(node):
    """The statements below ``node`` that run when the module is imported: every one but those
    inside a function (or lambda) body."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        if isinstance(child, ast.stmt):
            yield child
        yield from _statements(child)


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules that module ``name`` imports at module level."""
    base = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in _statements(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names if alias.name in modules}
        elif isinstance(node, ast.ImportFrom):
            target = node.module or ""
            if node.level:
                prefix = base.rsplit(".", node.level - 1)[0] if node.level > 1 else base
                target = f"{prefix}.{target}" if target else prefix
            for alias in node.names:
                if f"{target}.{alias.name}" in modules:
                    out.add(f"{target}.{alias.name}")
                elif target in modules:
                    out.add(target)
    return out - {name}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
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
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def _import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the modules it imports when imported, less the packages above it (a package's
    ``__init__`` re-exports its submodules: not a cycle of the modules themselves)."""
    return {
        name: {m for m in _imports(name, path, modules) if not name.startswith(m + ".")}
        for name, path in modules.items()
    }


def test_the_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_graph_of_a_package_shows_its_cycle(tmp_path):
    """A cycle through a relative import, a ``try`` and a class body is found; an import inside
    a function and the package's own ``__init__`` are not edges."""
    files = {
        "__init__.py": "from .a import A\n",
        "a.py": "from . import b\nA = 1\n",
        "b.py": "try:\n    from .c import C\nexcept ImportError:\n    C = None\n",
        "c.py": "class C:\n    import pkg.a as a\n",
        "d.py": "import pkg\n\ndef f():\n    from . import a\n",
    }
    (tmp_path / "pkg").mkdir()
    for name, text in files.items():
        (tmp_path / "pkg" / name).write_text(text, encoding="utf-8")
    graph = _import_graph(_modules(tmp_path, {"pkg": "pkg"}))
    assert graph["pkg"] == {"pkg.a"}
    assert graph["pkg.b"] == {"pkg.c"} and graph["pkg.c"] == {"pkg.a"}
    assert graph["pkg.d"] == set()
    assert _cycles(graph) == [["pkg.a", "pkg.b", "pkg.c"]]
    (tmp_path / "pkg" / "c.py").write_text("class C:\n    pass\n", encoding="utf-8")
    assert _cycles(_import_graph(_modules(tmp_path, {"pkg": "pkg"}))) == []


def test_no_import_cycle_between_modules():
    modules = _modules()
    assert "dran_lightning.localization.database" in modules
    assert "dran_lightning.world.scene" in modules
    graph = _import_graph(modules)
    assert "dran_lightning.io.images" in graph["dran_lightning.io.lists"]
    assert _cycles(graph) == []


def test_the_library_does_not_import_datamodules_or_callbacks():
    """``dran_lightning`` (the procedural world included) never imports the datamodules or the
    callbacks at module level: the application layer reaches them inside its functions."""
    modules = _modules()
    upward = ("dran_lightning.datamodules", "dran_lightning.callbacks")
    offenders = {
        name: sorted(m for m in _imports(name, path, modules) if m.startswith(upward))
        for name, path in modules.items()
        if not name.startswith(upward)
    }
    assert {name: found for name, found in offenders.items() if found} == {}
    world = _imports("dran_lightning.world.photos", modules["dran_lightning.world.photos"], modules)
    assert "dran_lightning.world.scene" in world  # photos textures scenes; scene knows no photos
    scene = _imports("dran_lightning.world.scene", modules["dran_lightning.world.scene"], modules)
    assert "dran_lightning.world.photos" not in scene
