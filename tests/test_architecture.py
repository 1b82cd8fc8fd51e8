"""The one-way architecture of the installed ``optislip`` package (docs/architecture.md, "Layers").

Every ``.py`` of the mapped folders is parsed (never imported); every ``optislip.*`` import it names is
resolved — at module level, inside functions, relative ones and constant ``importlib.import_module`` /
``find_spec`` names — to a module of the package. The test fails on any import cycle and on any import
from a lower layer into a higher one.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Layers, lowest first. A module may import its own layer and the layers below it, never one above.
#: Each entry is a module or a package prefix (``prefix.*``: the package and everything under it).
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("common", ("optislip.common.*",)),
    ("fmu", ("optislip.fmu_sources.*", "optislip.models.*", "optislip.cosim.build", "optislip.cosim.platforms",
             "optislip.cosim.fuzz",
             "optislip.cosim.state_corruption")),
    ("estimator", ("optislip.estimator", "optislip.estimator.onnx_guard", "optislip.estimator.onnx_model",
                   "optislip.estimator.codegen", "optislip.estimator.features", "optislip.estimator.reference",
                   "optislip.estimator.inversion", "optislip.estimator.peak_tracking", "optislip.estimator.streaming",
                   "optislip.estimator.rls",
                   "optislip.estimator.paper", "optislip.estimator.config", "optislip.cosim.export")),
    ("training", ("optislip.estimator.dataset", "optislip.estimator.closed_loop_data",
                  "optislip.estimator.evaluate", "optislip.estimator.train", "optislip.estimator.improved",
                  "optislip.estimator.mlp", "optislip.estimator.fit", "optislip.estimator.data_sources",
                  "optislip.estimator.ensemble", "optislip.estimator.closed_loop_check",
                  "optislip.estimator.extras", "optislip.estimator.recipe", "optislip.estimator.train_command",
                  "optislip.estimator.domain_data", "optislip.estimator.domain_report")),
    ("cosim", ("optislip.cosim", "optislip.cosim.*", "optislip.cosim.airframe", "optislip.cosim.rollout",
               "optislip.cosim.aircraft_campaign", "optislip.cosim.scenarios.aircraft")),
    ("cli", ("optislip.cosim.cli",)),
)

#: Known cycles being removed on another branch: (module, module) -> why. Empty when none is left.
KNOWN_CYCLES: dict[frozenset[str], str] = {}


def package_modules() -> dict[str, Path]:
    """``{dotted module name: file}`` for every .py of the folders pyproject.toml maps into ``optislip``."""
    with open(ROOT / "pyproject.toml", "rb") as f:
        mapping = tomllib.load(f)["tool"]["setuptools"]["package-dir"]
    mods: dict[str, Path] = {}
    for pkg, folder in mapping.items():
        for path in (ROOT / folder).glob("*.py"):
            name = pkg if path.stem == "__init__" else f"{pkg}.{path.stem}"
            mods[name] = path
    return mods


def layer_of(module: str) -> int:
    """Index in LAYERS of ``module``: the most specific entry naming it (exact names beat ``prefix.*``)."""
    best: tuple[int, int] | None = None  # (specificity, layer)
    for i, (_, entries) in enumerate(LAYERS):
        for e in entries:
            if e.endswith(".*"):
                base = e[:-2]
                if module == base or module.startswith(base + "."):
                    score = len(base)
                else:
                    continue
            elif module == e:
                score = len(e) + 1000
            else:
                continue
            if best is None or score > best[0]:
                best = (score, i)
    if best is None:
        raise KeyError(f"module {module} is in no layer of tests/test_architecture.py LAYERS: add it")
    return best[1]


def imports_of(module: str, path: Path, known: set[str]) -> set[str]:
    """The package modules ``module`` (at ``path``) imports, anywhere in its source."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    found: set[str] = set()

    def add(name: str) -> None:
        # the module itself if it is one, else the nearest enclosing package module
        while name and name not in known:
            name = name.rpartition(".")[0]
        if name:
            found.add(name)

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                add(sub if sub in known else source)
        elif isinstance(node, ast.Call):
            fn = node.func
            fname = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
            if fname in ("import_module", "find_spec", "__import__") and node.args \
                    and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
                add(node.args[0].value)
    found.discard(module)
    return {m for m in found if m.startswith("optislip.")}


def import_graph() -> dict[str, set[str]]:
    mods = package_modules()
    known = set(mods)
    return {m: imports_of(m, p, known) for m, p in mods.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


# ---- the checker itself, on graphs whose answer is known ----

def test_cycle_finder_finds_a_three_module_cycle_and_nothing_in_a_dag():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b", "c"}, "b": {"c"}, "c": set()}) == []


def test_resolver_sees_relative_function_level_and_importlib_imports(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("from .friction import X\n"
                   "def f():\n    from optislip.cosim import build, export\n"
                   "import importlib\n"
                   "def g():\n    return importlib.import_module('optislip.cosim.cli')\n"
                   "from optislip.cosim import simulate\n")
    known = {"optislip.common.friction", "optislip.common.m", "optislip.cosim", "optislip.cosim.build",
             "optislip.cosim.export", "optislip.cosim.cli"}
    assert imports_of("optislip.common.m", src, known) == {
        "optislip.common.friction", "optislip.cosim.build", "optislip.cosim.export", "optislip.cosim.cli",
        "optislip.cosim"}  # ``simulate`` is no module: the import is of the package (its lazy re-exports)


def test_layer_table_prefers_the_exact_entry():
    assert layer_of("optislip.cosim.cli") > layer_of("optislip.cosim.master") > layer_of("optislip.cosim.export")
    assert layer_of("optislip.cosim.build") < layer_of("optislip.cosim.export")
    with pytest.raises(KeyError, match="optislip.nowhere"):
        layer_of("optislip.nowhere")


# ---- the package ----

def test_every_module_of_the_package_is_found_and_has_a_layer():
    mods = package_modules()
    assert {"optislip.common", "optislip.cosim.cli", "optislip.cosim.build", "optislip.estimator.codegen",
            "optislip.fmu_sources", "optislip.models"} <= set(mods)
    for m in mods:
        layer_of(m)  # KeyError names a module nobody placed


def test_no_import_cycles():
    found = [c for c in cycles(import_graph()) if frozenset(c) not in KNOWN_CYCLES]
    assert found == [], f"import cycles: {found}"


def test_known_cycles_are_still_there():
    """An entry of KNOWN_CYCLES whose cycle is gone must be removed (so the exception cannot outlive it)."""
    found = {frozenset(c) for c in cycles(import_graph())}
    stale = [sorted(k) for k in KNOWN_CYCLES if not any(k <= c for c in found)]
    assert stale == [], f"these cycles are gone: remove them from KNOWN_CYCLES: {stale}"


def test_build_never_names_the_exporter():
    """cosim.build is below cosim.export: it never reaches the exporter (cosim.fmus, above both, does)."""
    text = (ROOT / "cosim" / "build.py").read_text(encoding="utf-8")
    assert "optislip.cosim.export" not in imports_of("optislip.cosim.build", ROOT / "cosim" / "build.py",
                                                     set(package_modules()))
    assert "import_module" not in text and "find_spec" not in text


def test_imports_only_go_down_the_layers():
    names = [n for n, _ in LAYERS]
    bad = [f"{m} ({names[layer_of(m)]}) imports {d} ({names[layer_of(d)]})"
           for m, deps in sorted(import_graph().items()) for d in sorted(deps) if layer_of(d) > layer_of(m)]
    assert bad == [], "imports going up the layers:\n" + "\n".join(bad)


def _edits_sys_path(tree: ast.AST) -> bool:
    """Whether the code calls a method of ``sys.path`` (insert, append, ...) or assigns to it."""
    def is_sys_path(n: ast.AST) -> bool:
        return isinstance(n, ast.Attribute) and n.attr == "path" and isinstance(n.value, ast.Name) \
            and n.value.id == "sys"

    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and is_sys_path(node.func.value):
            return True
        if isinstance(node, (ast.Assign, ast.AugAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            if any(is_sys_path(t) or (isinstance(t, ast.Subscript) and is_sys_path(t.value)) for t in targets):
                return True
    return False


def test_the_sys_path_check_sees_insert_and_assignment():
    assert _edits_sys_path(ast.parse("import sys\nsys.path.insert(0, 'x')"))
    assert _edits_sys_path(ast.parse("import sys\nsys.path[:0] = ['x']"))
    assert not _edits_sys_path(ast.parse("import sys\nprint(sys.path)"))


def test_no_code_edits_sys_path():
    """The package, its tests and benchmarks import through the installed package, never through sys.path."""
    folders = {"tests", "benchmarks"} | {p.relative_to(ROOT).parts[0] for p in package_modules().values()}
    offenders = [str(path.relative_to(ROOT)) for folder in sorted(folders) for path in sorted((ROOT / folder).rglob("*.py"))
                 if _edits_sys_path(ast.parse(path.read_text(encoding="utf-8")))]
    assert offenders == []


def test_benchmarks_import_nothing_from_the_tests():
    """Benchmarks run against the installed package; test machinery stays in tests/."""
    bad = []
    for path in sorted((ROOT / "benchmarks").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            bad += [f"{path.name}: {n}" for n in names if n.split(".")[0] in ("tests", "harness", "conftest")]
    assert bad == []

def test_the_architecture_doc_lists_every_module():
    """docs/architecture.md's module tree has one line per module: a new module gets its line."""
    doc = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    missing = [m for m, p in package_modules().items()
               if p.name != "__init__.py" and f" {p.name} " not in doc.replace("\n", " \n")]
    assert missing == [], f"modules missing from docs/architecture.md: {missing}"
