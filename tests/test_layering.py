"""The folder tree is the architecture (docs/design.md §2): who may import whom."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("shared", "kernels", "vehicle", "learner", "viable")
# what each package may import of the project's packages
ALLOWED = {"shared": {"shared"}, "kernels": {"shared", "kernels"}, "vehicle": {"shared", "kernels", "vehicle"},
           "learner": {"shared", "kernels", "vehicle", "learner"}}
# the simulator, and what runs it as a platform or as a stand-in car
SIMULATED = {"vehicle/sim", "vehicle/ros2/fake_car.py"}


def _imports(path: Path) -> set[str]:
    """Every module `path` imports (top level or inside functions)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _files(package: str):
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_each_package_imports_only_what_its_layer_may(package):
    bad = {}
    for path in _files(package):
        project = {name.split(".")[0] for name in _imports(path)} & set(PACKAGES)
        if project - ALLOWED[package]:
            bad[str(path.relative_to(ROOT))] = sorted(project - ALLOWED[package])
    assert not bad, bad


def test_the_car_side_reaches_the_simulator_only_on_the_simulated_platform():
    bad = []
    for path in _files("vehicle"):
        rel = path.relative_to(ROOT).as_posix()
        if any(rel == s or rel.startswith(s + "/") for s in SIMULATED):
            continue
        if any(name == "vehicle.sim" or name.startswith("vehicle.sim.") for name in _imports(path)):
            bad.append(rel)
    assert not bad, bad
