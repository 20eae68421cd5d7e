"""The layering of docs/architecture.md holds: each layer imports only the layers below it (or
its own), and no modules import each other in a circle, directly or through others. Both checks
count every import statement: at module level, inside functions and under ``TYPE_CHECKING``."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent / "drifteval"
# docs/architecture.md, "Layers": a module may import its own layer and the layers listed.
ALLOWED = {
    "_pytree": {"_jax"}, "_jax": set(), "_io": set(), "__init__": {"_jax"},
    "_precompiled": {"_io", "_jax"},  # the store of compiled programs
    "_lock": set(),
    "vehicle": {"_io", "_pytree", "_jax"},
    "scenario": {"_io", "vehicle", "_pytree", "_jax"},
    "control": {"_io", "scenario", "vehicle", "_pytree", "_jax", "_precompiled"},
    "sim": {"_io", "control", "scenario", "vehicle", "_pytree", "_jax", "_precompiled"},
    "campaign": {"_io", "_lock", "sim", "control", "scenario", "vehicle", "_pytree", "_jax",
                 "__init__"},
    "analysis": {"_io", "_lock", "campaign", "sim", "control", "scenario", "vehicle", "_pytree",
                 "_jax"},
    # figures of the numbers: plots/campaign.py draws analysis.stats' tables, plots/grid.py,
    # plots/compare.py and plots/s3_sides.py analysis.grid's, analysis.stability's and
    # analysis.s3_sides'; analysis never imports plots
    "plots": {"_io", "analysis", "campaign", "sim", "control", "scenario", "vehicle", "_pytree"},
    # what composes the numbers and the figures into pages (the report, the screening's output)
    "pages": {"_io", "plots", "analysis", "campaign", "sim", "control", "scenario", "vehicle",
              "_pytree"},
    "bench": {"_io", "campaign", "sim", "control", "scenario", "vehicle", "_pytree", "_jax", "__init__",
              "_precompiled"},
    "cli": {"_io", "bench", "pages", "analysis", "plots", "campaign", "sim", "control", "scenario",
            "vehicle", "_pytree", "_jax", "__init__", "_precompiled"},
}
# The one form of a deprecation warning is a leaf every layer may use.
ALLOWED["_deprecation"] = set()
for _imports in list(ALLOWED.values()):
    _imports.add("_deprecation")
ALLOWED["_deprecation"] = set()
# Imports against the table that are known, each with where it goes; an entry goes when its
# import does (test_known_exceptions_are_still_there says when).
KNOWN_EXCEPTIONS: set[tuple[str, str]] = set()


def _layer(module: str) -> str:
    parts = module.split(".")
    return "__init__" if len(parts) == 1 else parts[1]


def _module_name(path: Path, root: Path) -> str:
    rel = path.relative_to(root.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports(tree: ast.AST, top_level_only: bool) -> set[str]:
    """The drifteval modules (and the names imported from them, which may be submodules) that
    ``tree`` imports: every import statement, or with ``top_level_only`` the module body's."""
    out = set()
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.startswith("drifteval"):
                out.add(node.module)
                out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("drifteval"))
    return out


def graph(root: Path = ROOT, top_level_only: bool = False) -> dict[str, set[str]]:
    modules = {_module_name(p, root): p for p in root.rglob("*.py")}
    g = {}
    for name, path in modules.items():
        found = imports(ast.parse(path.read_text()), top_level_only)
        g[name] = {m for m in found if m in modules and m != name}
    return g


def violations(g: dict[str, set[str]], known: set[tuple[str, str]] = frozenset()) -> list[str]:
    """Every import of ``g`` against :data:`ALLOWED`, but the ``(importer, imported)`` pairs of
    ``known``."""
    bad = []
    for mod, targets in g.items():
        for t in targets:
            src, dst = _layer(mod), _layer(t)
            if src != dst and dst not in ALLOWED.get(src, set()) and (mod, t) not in known:
                bad.append(f"{mod} imports {t} ({src} may import {sorted(ALLOWED.get(src, ()))})")
    return bad


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    found, state, stack = [], {}, []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in sorted(g.get(n, ())):
            if state.get(m) == 1:
                found.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(g):
        if n not in state:
            visit(n)
    return found


def test_layers_import_only_downward():
    assert violations(graph(), KNOWN_EXCEPTIONS) == []


def test_known_exceptions_are_still_there():
    g = graph()
    gone = [pair for pair in KNOWN_EXCEPTIONS if pair[1] not in g.get(pair[0], ())]
    assert gone == [], "these imports have moved: drop them from KNOWN_EXCEPTIONS"


def test_no_import_circles_at_any_depth():
    # an import inside a function still ties the two modules together: each needs the other
    # to be understood, tested or moved, and the circle shows once the function runs
    assert cycles(graph()) == []


@pytest.mark.parametrize("source, expect", [
    ("from drifteval.campaign import spec\n", "drifteval.vehicle.params imports drifteval.campaign"),
    ("import drifteval.cli\n", "drifteval.vehicle.params imports drifteval.cli"),
    ("def f():\n    from drifteval.pages import report\n",
     "drifteval.vehicle.params imports drifteval.pages"),
])
def test_a_forbidden_import_is_caught(tmp_path, source, expect):
    tree = tmp_path / "drifteval"
    for path in ROOT.rglob("*.py"):
        dest = tree / path.relative_to(ROOT)
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(path.read_text())
    params = tree / "vehicle" / "params.py"
    params.write_text(source + params.read_text())
    assert any(v.startswith(expect) for v in violations(graph(tree)))


def test_a_circle_is_caught(tmp_path):
    pkg = tmp_path / "drifteval"
    (pkg / "vehicle").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "vehicle" / "__init__.py").write_text("")
    (pkg / "vehicle" / "a.py").write_text("from drifteval.vehicle import b\n")
    (pkg / "vehicle" / "b.py").write_text("import drifteval.vehicle.a\n")
    assert cycles(graph(pkg, top_level_only=True))


def test_a_circle_through_imports_inside_functions_is_caught(tmp_path):
    pkg = tmp_path / "drifteval"
    (pkg / "vehicle").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "vehicle" / "__init__.py").write_text("")
    (pkg / "vehicle" / "a.py").write_text(
        "def f():\n    from drifteval.vehicle.b import g\n\n    return g\n")
    (pkg / "vehicle" / "b.py").write_text(
        "def g():\n    import drifteval.vehicle.a\n\n    return drifteval.vehicle.a.f\n")
    assert cycles(graph(pkg, top_level_only=True)) == []  # invisible at module level
    assert cycles(graph(pkg)) == [["drifteval.vehicle.a", "drifteval.vehicle.b",
                                   "drifteval.vehicle.a"]]


def _documented_layers() -> dict[str, set[str]]:
    """docs/architecture.md's layer table: ``{layer: what it may import}``, read from the names in
    backticks of each row's last column ("every layer but X" spelled out); the leaf
    ``_deprecation``, which the text says every layer may use, added."""
    text = (ROOT.parent / "docs" / "architecture.md").read_text()
    table = text[text.index("| layer | what | may import |"):].split("\n\n")[0]
    out = {}
    for row in table.splitlines()[2:]:
        layers, _, may = row.strip().strip("|").split(" | ")
        names = {n.strip("/") for n in re.findall(r"`([^`]+)`", may)}
        if may.startswith("every layer but"):
            names = set(ALLOWED) - names - {"cli"}
        for layer in re.findall(r"`([^`]+)`", layers):
            out[layer.strip("/")] = names | {"_deprecation"}
    return out


def test_the_documented_layer_table_is_the_tested_one():
    documented = _documented_layers()
    for layer in ("vehicle", "scenario", "control", "sim", "campaign", "analysis", "plots",
                  "pages", "bench", "cli"):
        assert documented[layer] == ALLOWED[layer], layer
