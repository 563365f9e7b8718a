"""The workspace's packages form a tree of layers, and every import across packages is declared.

    flame_msgs -> flame_transport -> flame_sim -> flame_learning -> {flame_client, flame_server} -> flame_bringup

A package may import only packages of lower layers, and only those its package.xml names, so
the packages build and run unchanged under a full ROS 2 install (rosdep, colcon). Modules import
each other without cycles."""

import ast
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from ament_index_python.packages import get_packages_with_prefixes

ROOT = Path(os.environ.get("FLAME_ROOT", Path(__file__).resolve().parents[1]))
LAYERS = [{"flame_msgs"}, {"flame_transport"}, {"flame_sim"}, {"flame_learning"}, {"flame_client", "flame_server"},
          {"flame_bringup"}]
LAYER_OF = {package: level for level, packages in enumerate(LAYERS) for package in packages}
PYTHON_PACKAGES = sorted(p.parent.name for p in ROOT.glob("flame_*/setup.py"))
DEPEND_TAGS = ("depend", "exec_depend", "build_depend", "build_export_depend")


def declared(package: str) -> set[str]:
    root = ET.parse(ROOT / package / "package.xml").getroot()
    return {element.text.strip() for tag in DEPEND_TAGS for element in root.iter(tag)}


def python_files(package: str) -> list[Path]:
    return sorted((ROOT / package / package).rglob("*.py"))


def module_name(package: str, path: Path) -> str:
    parts = list(path.relative_to(ROOT / package).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(package: str, path: Path):
    """(imported module, line) for every import in a file, function-level ones included."""
    this = module_name(package, path)
    is_package = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = this.split(".")
                base = base[:len(base) - node.level + (1 if is_package else 0)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            yield target, node.lineno
            for alias in node.names:  # `from pkg import module` imports that module
                yield f"{target}.{alias.name}", node.lineno


def test_the_probes_are_code_the_graph_sees():
    """The probes behind docs/results/ live in flame_bringup/probes/, where these checks scan them;
    docs/results/ keeps outputs, READMEs and plots, no code."""
    from flame_bringup.probes import PROBES

    scanned = {module_name("flame_bringup", path) for path in python_files("flame_bringup")}
    assert {f"flame_bringup.probes.{module}" for module, _ in PROBES.values()} <= scanned
    code = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs" / "results").rglob("*.py"))
    assert not code, f"code under docs/results/ (probes go in flame_bringup/probes/): {code}"


def test_every_package_is_in_a_layer():
    assert set(PYTHON_PACKAGES) | {"flame_msgs"} == set(LAYER_OF)


@pytest.mark.parametrize("package", PYTHON_PACKAGES)
def test_every_cross_package_import_is_declared_in_package_xml(package):
    ros_packages = set(get_packages_with_prefixes())
    deps = declared(package)
    undeclared: dict[str, set[str]] = {}
    for path in python_files(package):
        for module, line in imports(package, path):
            top = module.split(".")[0]
            if top != package and top in ros_packages and top not in deps:
                undeclared.setdefault(top, set()).add(f"{path.relative_to(ROOT / package)}:{line}")
    assert not undeclared, f"{package}/package.xml does not declare: " + "; ".join(
        f"{top} (imported at {', '.join(sorted(where))})" for top, where in sorted(undeclared.items()))


@pytest.mark.parametrize("package", PYTHON_PACKAGES)
def test_packages_depend_only_on_lower_layers(package):
    upward = sorted(d for d in declared(package) if d in LAYER_OF and LAYER_OF[d] >= LAYER_OF[package])
    assert not upward, f"{package} (layer {LAYER_OF[package]}) depends on {upward}, which are not below it"


def test_client_and_server_share_code_only_through_lower_packages():
    for package, other in (("flame_client", "flame_server"), ("flame_server", "flame_client")):
        offending = [f"{p.relative_to(ROOT)}:{line}" for p in python_files(package)
                     for module, line in imports(package, p) if module.split(".")[0] == other]
        assert not offending, f"{package} imports {other}: {offending}"


def test_modules_import_each_other_without_cycles():
    modules = {module_name(pkg, p): (pkg, p) for pkg in PYTHON_PACKAGES for p in python_files(pkg)}
    edges = {name: sorted({m for m, _ in imports(pkg, path) if m in modules and m != name})
             for name, (pkg, path) in modules.items()}
    cycle = _find_cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def _find_cycle(edges: dict[str, list[str]]) -> list[str] | None:
    state, stack = {}, []

    def visit(node):
        state[node] = "open"
        stack.append(node)
        for target in edges[node]:
            if state.get(target) == "open":
                return stack[stack.index(target):] + [target]
            if target not in state and (found := visit(target)):
                return found
        state[node] = "done"
        stack.pop()
        return None

    for start in sorted(edges):
        if start not in state and (found := visit(start)):
            return found
    return None
