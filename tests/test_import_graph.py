"""The package import graph, read from the source with ``ast``: no cycles, and only the arrows
that docs/ARCHITECTURE.md ("Packages and the import matrix") allows.

Every import counts: module level, inside functions, and under ``TYPE_CHECKING`` (a type that
is all a module needs is a ``Protocol``, not an import)."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOTS = {"ogm_infer": REPO / "ogm_infer", "ogm_datasets": REPO / "datasets",
         "ogm_evaluation": REPO / "evaluation", "ogm_models": REPO / "models",
         "ogm_export": REPO / "export", "ogm_service": REPO / "service"}
LAYERS = {"ogm_infer": "core", "ogm_datasets": "datasets", "ogm_evaluation": "evaluation",
          "ogm_models": "models", "ogm_export": "export", "ogm_service": "service"}

# The layers each layer may import (besides itself).
ALLOWED = {
    "core": set(),
    "datasets": {"core"},
    "evaluation": {"datasets", "core"},
    "models": {"evaluation", "datasets", "core"},
    "export": {"models", "core"},
    "service": {"core"},
}


def layer(module: str) -> str:
    return LAYERS[module.split(".")[0]]


def modules() -> dict[str, Path]:
    found = {}
    for name, root in ROOTS.items():
        for path in root.rglob("*.py"):
            rel = path.relative_to(root).with_suffix("")
            parts = [name, *rel.parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def imports_of(module: str, path: Path, known: set[str]) -> set[str]:
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            # `from pkg import submodule` imports the submodule
            names = [f"{target}.{a.name}" if f"{target}.{a.name}" in known else target
                     for a in node.names]
        else:
            continue
        for n in names:
            while n and n not in known:   # `import a.b.c` of a name inside a module
                n = n.rpartition(".")[0]
            if n and n != module:
                out.add(n)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {m: imports_of(m, p, known) for m, p in mods.items()}


def test_no_import_cycles():
    g = graph()
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(g[m]):
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_only_allowed_arrows_between_layers():
    bad = sorted(f"{m} ({layer(m)}) -> {n} ({layer(n)})" for m, deps in graph().items()
                 for n in deps if layer(n) != layer(m) and layer(n) not in ALLOWED[layer(m)])
    assert not bad, "imports outside the matrix in docs/ARCHITECTURE.md:\n" + "\n".join(bad)


def test_the_graph_sees_the_imports_it_must_see():
    # The checker itself: a relative, a function-level and a TYPE_CHECKING import are found.
    g = graph()
    assert "ogm_infer.export_format" in g["ogm_infer.exported_model"]
    assert "ogm_datasets.segments" in g["ogm_datasets.prepare"]
    assert layer("ogm_datasets.sim.lidar") == "datasets" and layer("ogm_infer.warp") == "core"
