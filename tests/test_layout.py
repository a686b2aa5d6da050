"""The layout shows the architecture (docs/design.md): four import packages from this repo whose
imports go one way, no import cycle between modules (function-level imports included), the
folders of coa_hybrid in layers, and every module, class and function within a size budget."""

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("coa_hybrid", "planners", "models", "robots")
# package -> top-level modules it must never import
FORBIDDEN = {
    "robots": {"coa_hybrid", "planners", "models", "torch", "ompl"},
    "planners": {"coa_hybrid", "models", "torch", "mujoco"},
    "models": {"coa_hybrid", "planners", "robots", "mujoco", "pinocchio", "ompl", "coal"},
    "coa_hybrid": set(),
}
#: coa_hybrid's parts in layers: a part imports only from its own layer and those before it
LAYERS = (
    ("constants", "errors", "report"),
    ("sim", "tasks"),  # the world: the base scene, the tasks built on it, the environment running them
    ("affordances",),
    ("policy",),
    ("agents",),
    ("evaluation",),
    ("data",),
    ("training",),
    ("recipe",),  # the pipeline of collect, train and ablate commands
    ("arguments",),  # the command line's parser
    ("cli",),
)
MAX_MODULE_LINES, MAX_CLASS_LINES, MAX_FUNCTION_LINES = 500, 250, 80
#: "path:name" -> why it may exceed its budget (none today)
ALLOWED_SIZES: dict[str, str] = {}


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


def _imported(node: ast.AST, importer: str, is_package: bool) -> list[str]:
    """The absolute names an import statement imports (modules, or module.attribute)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if isinstance(node, ast.ImportFrom):
        if node.level:
            base = importer.split(".")[: len(importer.split(".")) - node.level + (1 if is_package else 0)]
            module = ".".join(base + ([node.module] if node.module else []))
        else:
            module = node.module or ""
        return [module] + [f"{module}.{a.name}" for a in node.names]
    return []


def import_graph() -> dict[str, set[str]]:
    """module -> the modules of the four packages it imports, at any depth of its code."""
    modules = _modules()

    def resolve(name: str) -> str | None:
        parts = name.split(".")
        for k in range(len(parts), 0, -1):
            if ".".join(parts[:k]) in modules:
                return ".".join(parts[:k])
        return None

    graph = {}
    for name, path in modules.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            for imported in _imported(node, name, path.name == "__init__.py"):
                target = resolve(imported)
                if target is not None and target != name:
                    deps.add(target)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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


@pytest.mark.parametrize("name", PACKAGES)
def test_package_imports_from_this_repo(name):
    mod = importlib.import_module(name)
    assert Path(mod.__file__).resolve().is_relative_to(ROOT / name)


@pytest.mark.parametrize("name", PACKAGES)
def test_imports_go_one_way(name):
    bad = {}
    for path in (ROOT / name).rglob("*.py"):
        tops = {n.split(".")[0] for node in ast.walk(ast.parse(path.read_text()))
                for n in _imported(node, "", False) if not isinstance(node, ast.ImportFrom) or not node.level}
        hits = tops & FORBIDDEN[name]
        if hits:
            bad[str(path.relative_to(ROOT))] = sorted(hits)
    assert not bad, f"forbidden imports: {bad}"


def test_no_import_cycle():
    found = cycles(import_graph())
    assert not found, f"import cycles: {found}"


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_coa_hybrid_parts_import_down_their_layers():
    layer = {part: i for i, parts in enumerate(LAYERS) for part in parts}
    bad = []
    for name, deps in import_graph().items():
        if not name.startswith("coa_hybrid."):
            continue
        part = name.split(".")[1]
        assert part in layer, f"{name}: {part!r} is in no layer of LAYERS; place it"
        for dep in deps:
            if dep.startswith("coa_hybrid.") and layer[dep.split(".")[1]] > layer[part]:
                bad.append(f"{name} -> {dep}")
    assert not bad, f"imports up the layers: {bad}"


def _sizes():
    for path in sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py")):
        rel = str(path.relative_to(ROOT))
        text = path.read_text()
        yield rel, "module", len(text.splitlines()), MAX_MODULE_LINES
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ClassDef):
                yield f"{rel}:{node.name}", "class", node.end_lineno - node.lineno + 1, MAX_CLASS_LINES
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield f"{rel}:{node.name}", "function", node.end_lineno - node.lineno + 1, MAX_FUNCTION_LINES


def test_modules_classes_and_functions_keep_their_size():
    over = [f"{where} ({kind}, {n} lines > {limit})" for where, kind, n, limit in _sizes()
            if n > limit and where not in ALLOWED_SIZES]
    assert not over, f"too long: {over}"
    stale = set(ALLOWED_SIZES) - {where for where, _, n, limit in _sizes() if n > limit}
    assert not stale, f"allowed but no longer too long (remove them): {sorted(stale)}"


def test_pyproject_lists_the_packages():
    text = (ROOT / "pyproject.toml").read_text()
    for name in PACKAGES:
        assert f'"{name}"' in text
