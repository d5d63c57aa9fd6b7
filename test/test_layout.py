"""The package's layout: sub-packages are layers that import only downwards, and no import circle.

An AST walk over ``cbc_ros/`` (imports inside functions included, so a late import cannot hide a circle)
builds the module graph; no package module is imported to do it.  The layers are the ones the
``__init__.py`` docstrings of ``cbc_ros.core`` and ``cbc_ros.ros`` state.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG_DIR = Path(__file__).resolve().parents[1] / "cbc_ros"

#: Layers, lowest first: a module of a layer may import its own layer and the ones before it only.
CORE_LAYERS = ["cbc_ros.core.fem", "cbc_ros.core.linalg", "cbc_ros.core.scene", "cbc_ros.core.observations",
               "cbc_ros.core.cbc"]
ROS_LAYERS = ["cbc_ros.ros.msgs", "cbc_ros.ros.runtime", "cbc_ros.ros.nodes", "cbc_ros.ros.client"]
PACKAGE_LAYERS = ["cbc_ros.core", "cbc_ros.resources", "cbc_ros.roi", "cbc_ros.ros", "cbc_ros.experiments", "cbc_ros.bench",
                  "cbc_ros.demo_plot", "cbc_ros.demo_loop", "cbc_ros.demo"]
ROS_PACKAGES = ("rclpy", "rcl_interfaces", "sensor_msgs", "std_msgs", "std_srvs", "geometry_msgs",
                "visualization_msgs", "diagnostic_msgs", "builtin_interfaces")


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, root: Path, modules: set) -> set:
    """Every module (of ``modules``, or external top-level name) that ``path`` imports, at any depth."""
    name = module_name(path, root)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            out.add(target)
            out.update(f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in modules)
    parents = {".".join(name.split(".")[:k]) for k in range(1, name.count(".") + 1)}   # imported anyway
    return {m for m in out if m in modules or not m.startswith(root.name)} - {name} - parents


def import_graph(root: Path = PKG_DIR) -> dict:
    """``{module: set of imported names}`` of every module under ``root`` (a package directory)."""
    files = sorted(root.rglob("*.py"))
    modules = {module_name(p, root) for p in files}
    return {module_name(p, root): imports_of(p, root, modules) for p in files}


def cycles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def layer_of(module: str, layers: list):
    for k, prefix in enumerate(layers):
        if module == prefix or module.startswith(prefix + "."):
            return k
    return None


def upward_imports(graph: dict, layers: list) -> list:
    """``(module, imported)`` pairs where a layer imports a later one."""
    bad = []
    for m, deps in sorted(graph.items()):
        k = layer_of(m, layers)
        for dep in sorted(deps):
            j = layer_of(dep, layers)
            if k is not None and j is not None and j > k:
                bad.append((m, dep))
    return bad


@pytest.fixture(scope="module")
def graph():
    return import_graph()


def test_the_checks_find_a_circle_and_an_upward_import():
    """The helpers are not vacuous: a made-up graph with both faults is caught."""
    g = {"a.fem.x": {"a.linalg.y"}, "a.linalg.y": {"a.fem.x"}, "a.fem.z": set()}
    assert cycles(g) == [["a.fem.x", "a.linalg.y"]]
    assert upward_imports(g, ["a.fem", "a.linalg"]) == [("a.fem.x", "a.linalg.y")]


def test_the_walk_sees_late_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "a.py").write_text("def f():\n    from . import b\n")
    (pkg / "sub" / "b.py").write_text("from .a import f\nfrom ..sub import a\n")
    g = import_graph(pkg)
    assert g["pkg.sub.a"] == {"pkg.sub.b"}
    assert {"pkg.sub.a"} <= g["pkg.sub.b"]
    assert cycles(g) == [["pkg.sub.a", "pkg.sub.b"]]


def test_no_import_circle_anywhere(graph):
    assert graph, "no module found"
    assert cycles(graph) == []


def test_core_layers_import_only_downwards(graph):
    assert upward_imports(graph, CORE_LAYERS) == []
    unplaced = [m for m in graph if m.startswith("cbc_ros.core.") and layer_of(m, CORE_LAYERS) is None]
    assert unplaced == [], "every core module belongs to a layer"


def test_ros_layers_import_only_downwards(graph):
    assert upward_imports(graph, ROS_LAYERS) == []
    unplaced = [m for m in graph if m.startswith("cbc_ros.ros.") and layer_of(m, ROS_LAYERS) is None]
    assert unplaced == []


def test_package_layers_import_only_downwards(graph):
    assert upward_imports(graph, PACKAGE_LAYERS) == []
    unplaced = [m for m in graph if m != "cbc_ros" and layer_of(m, PACKAGE_LAYERS) is None]
    assert unplaced == [], "every module belongs to a layer"


def test_core_knows_nothing_of_ros_or_the_rest_of_the_package(graph):
    bad = [(m, d) for m, deps in graph.items() if m.startswith("cbc_ros.core")
           for d in deps if d.split(".")[0] in ROS_PACKAGES
           or (d.startswith("cbc_ros.") and not d.startswith("cbc_ros.core"))]
    assert bad == []


def test_message_codecs_do_not_use_rclpy(graph):
    bad = [(m, d) for m, deps in graph.items() if m.startswith("cbc_ros.ros.msgs")
           for d in deps if d.split(".")[0] in ("rclpy", "rcl_interfaces")]
    assert bad == []


def test_every_package_says_what_it_holds():
    for init in sorted(PKG_DIR.rglob("__init__.py")):
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and len(doc) > 40, f"{init.relative_to(PKG_DIR.parent)} has no docstring"
