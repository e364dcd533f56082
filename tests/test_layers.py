"""Dependencies flow one way: no import circle among hmlib's modules (imports inside functions
included), and no lower layer imports a higher one."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "hmlib"

#: what the notebooks' side (labels, params, results, tables, launch) never imports: the simulator,
#: the models and everything that trains (launch starts the sweep as a subprocess)
_NO_RUNNERS: tuple[str, ...] = ("hmlib.sim", "hmlib.models", "hmlib.ppo", "hmlib.experiments", "hmlib.grid",
                                "hmlib.sweep", "hmlib.cluster", "hmlib.cli")

#: module prefix -> prefixes it must never import (the layers: sim -> env API <- ppo -> runners ->
#: grid -> sweep / cluster -> CLI; models independent of the simulator; for the notebooks: labels ->
#: params -> results -> tables -> figures, with launch beside tables)
FORBIDDEN: dict[str, tuple[str, ...]] = {
    "hmlib.sim": ("hmlib.models", "hmlib.ppo", "hmlib.experiments", "hmlib.grid", "hmlib.sweep", "hmlib.cluster"),
    "hmlib.models": ("hmlib.sim", "hmlib.ppo", "hmlib.experiments", "hmlib.grid", "hmlib.sweep", "hmlib.cluster"),
    "hmlib.config": ("hmlib.experiments", "hmlib.ppo", "hmlib.grid", "hmlib.sweep"),
    "hmlib.precision": ("hmlib.experiments", "hmlib.ppo", "hmlib.grid", "hmlib.sweep"),
    "hmlib.costs": ("hmlib.experiments", "hmlib.grid", "hmlib.sweep", "hmlib.cluster"),
    "hmlib.storage": ("hmlib.experiments", "hmlib.ppo", "hmlib.grid", "hmlib.sweep", "hmlib.cluster"),
    "hmlib.ppo": ("hmlib.experiments", "hmlib.grid", "hmlib.sweep", "hmlib.cluster"),
    "hmlib.experiments": ("hmlib.grid", "hmlib.sweep", "hmlib.cluster", "hmlib.cli"),
    "hmlib.grid": ("hmlib.sweep", "hmlib.cluster", "hmlib.cli"),
    "hmlib.cluster": ("hmlib.sweep", "hmlib.cli"),
    "hmlib.labels": _NO_RUNNERS + ("hmlib.params", "hmlib.results", "hmlib.tables", "hmlib.launch", "hmlib.figures"),
    "hmlib.params": _NO_RUNNERS + ("hmlib.results", "hmlib.tables", "hmlib.launch", "hmlib.figures"),
    "hmlib.results": _NO_RUNNERS + ("hmlib.tables", "hmlib.launch", "hmlib.figures"),
    "hmlib.tables": _NO_RUNNERS + ("hmlib.launch", "hmlib.figures"),
    "hmlib.launch": _NO_RUNNERS + ("hmlib.tables", "hmlib.figures"),
}


def _modules() -> dict[str, Path]:
    out = {}
    for p in ROOT.rglob("*.py"):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the hmlib modules it imports anywhere in its file (a package's own __init__ left out
    for its submodules: importing a sibling through the package is not a circle)."""
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, path in mods.items():
        pkg = m if path.name == "__init__.py" else m.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                    base = ".".join(up + ([node.module] if node.module else []))
                subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in mods]
                targets = subs or [base]
            for t in targets:
                if t in mods and t != m and not (m.startswith(t + ".") and mods[t].name == "__init__.py"):
                    graph[m].add(t)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(v: str) -> list[str] | None:
        state[v] = 1
        stack.append(v)
        for w in sorted(graph[v]):
            if state.get(w) == 1:
                return stack[stack.index(w):] + [w]
            if w not in state:
                found = visit(w)
                if found:
                    return found
        stack.pop()
        state[v] = 2
        return None

    for v in sorted(graph):
        if v not in state:
            found = visit(v)
            if found:
                return found
    return None


def test_no_import_circle_anywhere():
    cycle = _cycle(import_graph())
    assert cycle is None, "import circle: " + " -> ".join(cycle)


def test_no_lower_layer_imports_a_higher_one():
    bad = [f"{m} imports {t}" for m, targets in import_graph().items() for low, banned in FORBIDDEN.items()
           if m == low or m.startswith(low + ".") for t in targets if any(t == b or t.startswith(b + ".")
                                                                          for b in banned)]
    assert not bad, bad


def test_the_checker_sees_a_circle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
