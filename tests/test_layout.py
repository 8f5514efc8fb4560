"""The house's shape, kept by a test (issue 76): no function over ~80 lines in the library or the entry points, no
import circle inside the library, and the env backends never import the loop."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_FUNCTION_LINES = 80


def _modules(package: str = "ambs_jax") -> dict[str, Path]:
    out = {}
    for p in sorted((ROOT / package).rglob("*.py")):
        rel = p.relative_to(ROOT).with_suffix("")
        out[".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)] = p
    return out


def _imports(path: Path, known: dict) -> set[str]:
    """The library modules `path` imports anywhere (module level or inside functions)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("ambs_jax"):
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub in known else node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("ambs_jax"))
    return {m for m in found if m in known}


def _cycles(graph: dict[str, set]) -> list[list[str]]:
    cycles, state = [], {}

    def visit(u, stack):
        state[u] = "open"
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == "open":
                cycles.append(stack[stack.index(v):] + [v])
            elif v not in state:
                visit(v, stack)
        stack.pop()
        state[u] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    return cycles


def test_no_function_is_longer_than_80_lines():
    long = []
    for package in ("ambs_jax", "experiments"):
        for p in sorted((ROOT / package).rglob("*.py")):
            for node in ast.walk(ast.parse(p.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = node.end_lineno - node.lineno + 1
                    if n > MAX_FUNCTION_LINES:
                        long.append(f"{p.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, "functions over 80 lines: " + "; ".join(long)


def test_the_library_has_no_import_circle():
    mods = _modules()
    graph = {m: _imports(p, mods) - {m} for m, p in mods.items()}
    assert not _cycles(graph), " | ".join(" -> ".join(c) for c in _cycles(graph))


def test_envs_never_import_the_loop():
    mods = _modules()
    for m, p in mods.items():
        if m.startswith("ambs_jax.envs"):
            assert not {x for x in _imports(p, mods) if x.startswith("ambs_jax.training")}, m


def test_the_checks_see_a_circle_and_a_long_function():
    """The checkers themselves: a two-module circle is found; a 3-module chain is not a circle."""
    assert _cycles({"a": {"b"}, "b": {"a"}}) == [["a", "b", "a"]]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []
    src = "def f():\n" + "    x = 1\n" * 90
    fn = ast.parse(src).body[0]
    assert fn.end_lineno - fn.lineno + 1 > MAX_FUNCTION_LINES
