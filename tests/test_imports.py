"""The package's modules import one another without a cycle (module-level imports, those under
``if TYPE_CHECKING:`` included; imports inside functions are the allowed way to reach upward)."""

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


def _modules() -> dict[str, Path]:
    modules = {}
    for folder, package in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = [package, *path.relative_to(ROOT / folder).with_suffix("").parts]
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _statements(body):
    for node in body:
        if isinstance(node, ast.If):  # e.g. TYPE_CHECKING blocks
            yield from _statements(node.body)
        else:
            yield node


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules that module ``name`` imports at module level."""
    base = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in _statements(ast.parse(path.read_text(encoding="utf-8")).body):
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


def test_the_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle_between_modules():
    modules = _modules()
    assert "dran_lightning.localization.database" in modules
    assert "dran_lightning.world.scene" in modules
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    assert "dran_lightning.io.images" in graph["dran_lightning.io.lists"]
    # a package's __init__ re-exports its submodules: not a cycle of the modules themselves
    graph = {
        name: {m for m in imports if not name.startswith(m + ".")}
        for name, imports in graph.items()
    }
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
