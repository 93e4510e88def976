"""The package layout rules of docs/ARCHITECTURE.md: no import cycle between partpose modules, no long files, no
estimator stage importing another stage of its level."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "partpose"
MAX_LINES = 450
#: The stage packages of ``partpose.estimators``: each may import ``base``, ``common`` and itself, never another.
STAGES = ("detect", "coarse", "refine", "verify")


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
    long = {str(p.relative_to(SRC)): n for p in SRC.rglob("*.py") if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"over {MAX_LINES} lines (split along a seam): {long}"


def stage_crossings(sources: dict[str, str], mods: dict[str, Path]) -> list[str]:
    """``module -> imported module`` for every import (module level or in a function body) from one estimator
    stage package into another; ``sources``: module name -> its text."""
    out = []
    for m, text in sorted(sources.items()):
        parts = m.split(".")
        if len(parts) < 3 or parts[1] != "estimators" or parts[2] not in STAGES:
            continue
        for d in sorted(_imports(ast.parse(text), m, mods)):
            dp = d.split(".")
            if len(dp) >= 3 and dp[1] == "estimators" and dp[2] in STAGES and dp[2] != parts[2]:
                out.append(f"{m} -> {d}")
    return out


def test_no_stage_imports_another_stage():
    """detect / coarse / refine / verify are one level: maths two of them need lives in ``estimators.common``."""
    mods = _modules()
    assert {m.split(".")[2] for m in mods if m.startswith("partpose.estimators.") and m.count(".") >= 2} >= set(STAGES)
    crossings = stage_crossings({m: p.read_text() for m, p in mods.items()}, mods)
    assert not crossings, "a stage imports another stage (move the shared code to estimators/common): " + "; ".join(
        crossings)


def test_the_stage_rule_sees_module_and_function_body_imports():
    mods = _modules()
    sources = {
        "partpose.estimators.refine.probe": "def f():\n    from partpose.estimators.verify.verifier import PoseVerifier\n",
        "partpose.estimators.coarse.probe": "import partpose.estimators.detect.detector\n",
        "partpose.estimators.verify.probe": "from partpose.estimators.common.contour import pixels_of\n"
                                            "from partpose.estimators.verify.shading import shading_fit\n",
        "partpose.estimators.presets.probe": "from partpose.estimators.refine.region import RegionRefiner\n",
    }
    assert stage_crossings(sources, mods) == [
        "partpose.estimators.coarse.probe -> partpose.estimators.detect.detector",
        "partpose.estimators.refine.probe -> partpose.estimators.verify.verifier"]
