"""The four import packages come from this repo, and imports only go the way DESIGN.md says."""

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


@pytest.mark.parametrize("name", PACKAGES)
def test_package_imports_from_this_repo(name):
    mod = importlib.import_module(name)
    assert Path(mod.__file__).resolve().is_relative_to(ROOT / name)


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("name", PACKAGES)
def test_imports_go_one_way(name):
    bad = {}
    for path in (ROOT / name).rglob("*.py"):
        hits = _imports(path) & FORBIDDEN[name]
        if hits:
            bad[str(path.relative_to(ROOT))] = sorted(hits)
    assert not bad, f"forbidden imports: {bad}"


def test_pyproject_lists_the_packages():
    text = (ROOT / "pyproject.toml").read_text()
    for name in PACKAGES:
        assert f'"{name}"' in text
