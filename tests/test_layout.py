"""The package layout rules of docs/ARCHITECTURE.md: no import cycle between partpose modules, no long files."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "partpose"
MAX_LINES = 450
#: estimators/ is regrouped by stage in the second half of issue 26 (after the registration speed work); its files
#: join the line limit then.
LINE_LIMIT_LATER = ("estimators",)


def _modules() -> dict[str, Path]:
    out = {}
    for p in SRC.rglob("*.py"):
        parts = p.relative_to(SRC.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def _imports(tree: ast.AST, module: str, mods: dict) -> set[str]:
    """partpose modules imported anywhere in ``tree`` (function bodies included, ``if TYPE_CHECKING`` blocks not)."""
    skip = {id(b) for n in ast.walk(tree) if isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test)
            for b in ast.walk(n)}
    out = set()
    for n in ast.walk(tree):
        if id(n) in skip:
            continue
        if isinstance(n, ast.Import):
            out |= {a.name for a in n.names}
        elif isinstance(n, ast.ImportFrom):
            base = n.module or ""
            if n.level:
                base = ".".join(module.split(".")[: -n.level] + ([base] if base else []))
            out |= {f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in n.names}
    return {m for m in out if m in mods}


def test_no_import_cycle_between_modules():
    """Package ``__init__`` re-exports aside (they import their own modules by design)."""
    mods = _modules()
    graph = {m: {d for d in _imports(ast.parse(p.read_text()), m, mods) if mods[d].name != "__init__.py"}
             for m, p in mods.items() if p.name != "__init__.py"}
    state: dict[str, int] = {}  # 1 on the current path, 2 done
    cycles = []

    def visit(m, path):
        state[m] = 1
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                cycles.append(path[path.index(d):] + [d])
            elif d not in state:
                visit(d, path + [d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_no_file_over_the_line_limit():
    long = {str(p.relative_to(SRC)): n for p in SRC.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES and p.relative_to(SRC).parts[0] not in LINE_LIMIT_LATER}
    assert not long, f"over {MAX_LINES} lines (split along a seam): {long}"
