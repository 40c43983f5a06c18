"""The import graph of the packages, read from the sources (ast; nothing is imported).

- No cycle between modules: a module may import another only if that one does not import it back,
  directly or through others. Every import counts, also one inside a function (it still ties the two
  modules together). ``from pkg import name`` is an edge to ``pkg.name`` where that is a module, else to
  ``pkg``; a package's ``__init__`` is the module ``pkg``.
- The ROS-free core (tsm_sim except node.py and rostool.py, and tsm_msgs_py) imports no rclpy when it is
  imported: neither itself at module level nor through a project module it imports at module level.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("tsm_sim", "tsm_monitor", "tsm_msgs_py")
ROS_MODULES = {"tsm_sim.node", "tsm_sim.rostool"}


def module_files(root, packages=PACKAGES):
    """{dotted module name: path} of every .py file under the packages."""
    out = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _module_level(tree):
    """The statements run when the module is imported: top level, into if/try/with, not into functions."""
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        yield node
        todo.extend(ast.iter_child_nodes(node))


def imports_of(name, path, modules, module_level_only=False):
    """The modules ``name`` imports: project modules by their dotted name, others by their top name."""
    tree = ast.parse(path.read_text(), str(path))
    nodes = _module_level(tree) if module_level_only else ast.walk(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(base + ([node.module] if node.module else []))
            else:
                base = node.module
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for t in targets:
            while t not in modules and "." in t and t.split(".")[0] in PACKAGES:
                t = t.rpartition(".")[0]  # pkg.module.attribute -> pkg.module
            out.add(t if t in modules else t.split(".")[0])
    out.discard(name)
    return out


def graph(root=ROOT, packages=PACKAGES, module_level_only=False):
    """{module: set of the project modules it imports} and {module: set of every top-level name it imports}."""
    modules = module_files(root, packages)
    edges, everything = {}, {}
    for name, path in modules.items():
        imp = imports_of(name, path, modules, module_level_only)
        everything[name] = imp
        edges[name] = {m for m in imp if m in modules}
    return edges, everything


def find_cycle(edges):
    """One import cycle as [m1, m2, ..., m1], or None (depth-first search)."""
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for n in sorted(edges.get(m, ())):
            if state.get(n) == "open":
                return stack[stack.index(n) :] + [n]
            if n not in state:
                found = visit(n)
                if found:
                    return found
        stack.pop()
        state[m] = "done"
        return None

    for m in sorted(edges):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def test_the_packages_have_no_import_cycle():
    edges, _ = graph()
    assert len(edges) > 40 and "tsm_sim.study.grid" in edges  # the packages were read
    assert "tsm_sim.scene" in edges["tsm_sim.study.grid"]  # and their imports resolved
    assert "tsm_sim.study.grid" in edges["tsm_sim.study"]
    cycle = find_cycle(edges)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_ros_free_core_imports_no_rclpy():
    edges, names = graph(module_level_only=True)
    core = [m for m in edges if (m.startswith("tsm_sim") and m not in ROS_MODULES) or m.startswith("tsm_msgs_py")]
    assert "tsm_sim.simulator" in core and "tsm_msgs_py.contract" in core
    for m in core:
        seen, todo = set(), [m]
        while todo:  # what importing m imports, within the project
            k = todo.pop()
            if k not in seen:
                seen.add(k)
                todo.extend(edges[k])
        ros = sorted(k for k in seen if "rclpy" in names[k] or k in ROS_MODULES)
        assert not ros, f"importing {m} imports rclpy through {', '.join(ros)}"


def test_the_checks_find_a_cycle_and_a_module_level_rclpy(tmp_path):
    """The two checks on a small tree: a cycle through a function-level import, and rclpy at module level
    only where it is not inside a function."""
    pkg = tmp_path / "tsm_sim"
    (pkg / "study").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "study" / "__init__.py").write_text("from .grid import case_label\n")
    (pkg / "study" / "grid.py").write_text("def case_label():\n    return 1\n")
    (pkg / "plots.py").write_text("import rclpy\n\ndef f():\n    from .study import case_label\n")
    (pkg / "lazy.py").write_text("def f():\n    import rclpy\n")
    edges, _ = graph(tmp_path, ("tsm_sim",))
    assert find_cycle(edges) is None and edges["tsm_sim.plots"] == {"tsm_sim.study"}
    (pkg / "study" / "grid.py").write_text("from .. import plots\n")
    edges, _ = graph(tmp_path, ("tsm_sim",))
    assert find_cycle(edges) == ["tsm_sim.plots", "tsm_sim.study", "tsm_sim.study.grid", "tsm_sim.plots"]
    _, names = graph(tmp_path, ("tsm_sim",), module_level_only=True)
    assert "rclpy" in names["tsm_sim.plots"] and "rclpy" not in names["tsm_sim.lazy"]


OWN_PUBLIC = (
    "tsm_sim.study",
    "tsm_sim.calibrate",
    "tsm_sim.counting",
    "tsm_monitor.efficiency",
    "tsm_monitor.rerun_log",
    "tsm_msgs_py",
)


@pytest.mark.parametrize("module", sorted(m for m in module_files(ROOT) if m.startswith(OWN_PUBLIC)))
def test_these_modules_import_public_names_only(module):
    """The study package, calibrate, the efficiency and quaternion code use each other's public names only
    (a leading underscore stays inside its module)."""
    path = module_files(ROOT)[module]
    bad = [
        (node.lineno, a.name)
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").split(".")[0] in PACKAGES)
        for a in node.names
        if a.name.startswith("_")
    ]
    assert not bad, f"{module} imports private names: {bad}"
