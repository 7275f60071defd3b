"""The package import graph, read from the source with ``ast``: no cycles, and only the arrows
that docs/ARCHITECTURE.md ("Packages and the import matrix") allows.

Every import counts: module level, inside functions, and under ``TYPE_CHECKING`` (a type that
is all a module needs is a ``Protocol``, not an import). So does every module loaded by name:
``importlib.import_module("...")`` and ``__import__("...")`` with a constant name (relative
names against the ``package`` they are given, or the module's own package when that is not a
constant), and any string constant that names a module of the repository, alone or as an entry
string ``"module:attribute"`` (a table of modules to load later is an import all the same),
except a logger's name (``logging.getLogger("ogm_service")``), which loads nothing.
Entry points declared in pyproject.toml are not modules and are not read."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOTS = {"ogm_infer": REPO / "ogm_infer", "ogm_datasets": REPO / "datasets",
         "ogm_evaluation": REPO / "evaluation", "ogm_models": REPO / "models",
         "ogm_export": REPO / "export", "ogm_service": REPO / "service",
         "ogm_bench": REPO / "bench"}
LAYERS = {"ogm_infer": "core", "ogm_datasets": "datasets", "ogm_evaluation": "evaluation",
          "ogm_models": "models", "ogm_export": "export", "ogm_service": "service",
          "ogm_bench": "bench"}

# The layers each layer may import (besides itself).
ALLOWED = {
    "core": set(),
    "datasets": {"core"},
    "evaluation": {"datasets", "core"},
    "models": {"evaluation", "datasets", "core"},
    "export": {"models", "core"},
    "service": {"core"},
    "bench": {"service", "export", "models", "evaluation", "datasets", "core"},
}


def layer(module: str) -> str:
    return LAYERS[module.split(".")[0]]


def modules(roots: dict[str, Path] = ROOTS) -> dict[str, Path]:
    found = {}
    for name, root in roots.items():
        for path in root.rglob("*.py"):
            rel = path.relative_to(root).with_suffix("")
            parts = [name, *rel.parts]
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def _resolve(name: str, package: str) -> str:
    """``name`` as importlib reads it: leading dots climb from ``package``."""
    level = len(name) - len(name.lstrip("."))
    if not level:
        return name
    base = package.split(".")
    base = base[:len(base) - (level - 1)]
    return ".".join(base + ([name[level:]] if name[level:] else []))


def _called_name(call: ast.Call) -> str | None:
    f = call.func
    return f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else None


def _loaded_by_name(call: ast.Call, module: str, package: str) -> str | None:
    """The module an ``importlib.import_module`` or ``__import__`` call loads, when its name
    is a constant."""
    fname = _called_name(call)
    if fname not in ("import_module", "__import__") or not call.args:
        return None
    first = call.args[0]
    if not (isinstance(first, ast.Constant) and isinstance(first.value, str)):
        return None
    if fname == "__import__" or not first.value.startswith("."):
        return first.value
    anchor = call.args[1] if len(call.args) > 1 else next(
        (k.value for k in call.keywords if k.arg == "package"), None)
    if isinstance(anchor, ast.Constant) and isinstance(anchor.value, str):
        return _resolve(first.value, anchor.value)
    if isinstance(anchor, ast.Name) and anchor.id == "__name__":
        return _resolve(first.value, module)
    return _resolve(first.value, package)   # __package__, or a value this reading cannot know


def imports_of(module: str, source: str, known: set[str], is_package: bool = False) -> set[str]:
    """The known modules that ``module`` (whose text is ``source``) imports or loads by name."""
    package = module if is_package else module.rpartition(".")[0]
    tree = ast.parse(source)
    logger_names = {id(arg) for node in ast.walk(tree) if isinstance(node, ast.Call)
                    and _called_name(node) == "getLogger" for arg in node.args}
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve("." * node.level + (node.module or ""), package)
            # `from pkg import submodule` imports the submodule
            names = [f"{target}.{a.name}" if f"{target}.{a.name}" in known else target
                     for a in node.names]
        elif isinstance(node, ast.Call):
            loaded = _loaded_by_name(node, module, package)
            names = [loaded] if loaded else []
        elif (isinstance(node, ast.Constant) and isinstance(node.value, str)
              and id(node) not in logger_names):
            held = node.value.partition(":")[0]
            names = [held] if held in known else []
        else:
            continue
        for n in names:
            while n and n not in known:   # `import a.b.c` of a name inside a module
                n = n.rpartition(".")[0]
            if n and n != module:
                out.add(n)
    return out


def graph(roots: dict[str, Path] = ROOTS) -> dict[str, set[str]]:
    mods = modules(roots)
    known = set(mods)
    return {m: imports_of(m, p.read_text(), known, p.name == "__init__.py") for m, p in mods.items()}


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    state: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(g[m]):
            if state.get(n) == 1:
                found.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m)
    return found


def test_no_import_cycles():
    found = cycles(graph())
    assert not found, "import cycles:\n" + "\n".join(" -> ".join(c) for c in found)


def test_only_allowed_arrows_between_layers():
    bad = sorted(f"{m} ({layer(m)}) -> {n} ({layer(n)})" for m, deps in graph().items()
                 for n in deps if layer(n) != layer(m) and layer(n) not in ALLOWED[layer(m)])
    assert not bad, "imports outside the matrix in docs/ARCHITECTURE.md:\n" + "\n".join(bad)


def test_every_module_belongs_to_a_layer():
    assert set(ROOTS) == set(LAYERS) and set(ALLOWED) == set(LAYERS.values())
    assert all(layer(m) in ALLOWED for m in graph())


def test_the_graph_sees_the_imports_it_must_see():
    # The checker on real modules: a relative, a function-level and a TYPE_CHECKING import.
    g = graph()
    assert "ogm_infer.export_format" in g["ogm_infer.exported_model"]
    assert "ogm_datasets.segments" in g["ogm_datasets.prepare"]
    assert "ogm_datasets.sim.cli" in g["ogm_datasets.prepare"]
    assert layer("ogm_datasets.sim.lidar") == "datasets" and layer("ogm_infer.warp") == "core"


KNOWN = {"pkg", "pkg.a", "pkg.b", "pkg.sub", "pkg.sub.c", "pkg.sub.d", "other"}


def test_the_checker_counts_modules_loaded_by_name():
    source = '''
import importlib
def load(name):
    importlib.import_module("pkg.b")
    __import__("other")
    importlib.import_module(".d", __package__)
    importlib.import_module("..a", package="pkg.sub")
    importlib.import_module(name)              # not a constant: nothing to read
'''
    # "pkg.sub", the anchor, is a module name held in a string as well.
    assert imports_of("pkg.sub.c", source, KNOWN) == {"pkg.b", "other", "pkg.sub.d", "pkg.a", "pkg.sub"}
    entry = 'PLUGINS = {"b": "pkg.b:make", "d": "pkg.sub.d"}\nNOTE = "pkg.bee is not a module"\n'
    assert imports_of("pkg.a", entry, KNOWN) == {"pkg.b", "pkg.sub.d"}
    # A logger named after its package loads nothing; the same string elsewhere still counts.
    logger = 'import logging\nlog = logging.getLogger("pkg")\nTABLE = ("pkg.b",)\n'
    assert imports_of("pkg.a", logger, KNOWN) == {"pkg.b"}
    # `from . import x` in a package's __init__ climbs from the package itself.
    assert imports_of("pkg.sub", "from . import c\nfrom .. import a\n", KNOWN, is_package=True) \
        == {"pkg.sub.c", "pkg.a"}


def test_a_cycle_through_a_name_loaded_module_is_a_cycle():
    g = {m: imports_of(m, src, KNOWN) for m, src in {
        "pkg": "", "pkg.sub": "", "pkg.sub.d": "", "other": "",
        "pkg.a": 'import importlib\nfor n in ("pkg.b",):\n    importlib.import_module(n)\n',
        "pkg.b": "from .a import helper\n",
        "pkg.sub.c": ""}.items()}
    assert cycles(g) == [["pkg.a", "pkg.b", "pkg.a"]]
