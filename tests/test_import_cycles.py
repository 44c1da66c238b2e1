"""No two vbm modules import each other, even for type hints only (issue 18).

Every import is read statically with ``ast``: module level, ``if TYPE_CHECKING:`` and lazy ones
inside functions (a lazy import only hides a cycle from the interpreter, not from the reader).
Importing a package (its ``__init__`` re-exports) is not counted. A cycle means two modules
share one job and should be split (e.g. a result dataclass in its own module, as
vbm/evaluate/result.py and vbm/stereo/result.py do).
"""
from __future__ import annotations

import ast
from pathlib import Path

VBM = Path(__file__).resolve().parent.parent / "vbm"


def _modules() -> dict[str, Path]:
    out = {}
    for p in VBM.rglob("*.py"):
        parts = p.relative_to(VBM.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    found: set[str] = set()

    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
    return {m for m in found if m in modules and modules[m].name != "__init__.py"}


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as a list of modules, or None (depth-first search)."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(v: str) -> list[str] | None:
        state[v] = 1
        stack.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                return stack[stack.index(w):] + [w]
            if w not in state and (found := dfs(w)):
                return found
        state[v] = 2
        stack.pop()
        return None

    for v in sorted(graph):
        if v not in state and (found := dfs(v)):
            return found
    return None


def test_no_module_imports_one_that_imports_it_back():
    modules = _modules()
    graph = {m: _imports(p, modules) for m, p in modules.items()}
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
