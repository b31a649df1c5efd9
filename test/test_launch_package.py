"""The launch package's shape (issue 20): the node table costs no ROS import, one list
of arms, no import cycle through the launch and the bag tools that read its table, and
no test that loads a bench."""

import ast
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "cst_ros"
# the modules the launch's split touched: none of them may be on an import cycle
ACYCLIC = ("cst_ros.launch", "cst_ros.bag_evaluate", "cst_ros.bag_plot", "cst_ros.bag_drive")


def test_the_node_table_imports_only_the_standard_library():
    # the ros2 launch file and the benches import it (ros2cli's Python has no scipy)
    code = (
        "import sys; import cst_ros.launch.graph as g; g.GRAPH, g.CONTROLLER, g.GROUPS; "
        "print(sorted(m for m in sys.modules if m.startswith(('cst_ros', 'rclpy', 'numpy'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["['cst_ros',", "'cst_ros.launch',", "'cst_ros.launch.graph']"]


def test_the_graph_arms_are_the_core_arms_that_are_fvi_nodes():
    from cst_ros.core.experiment import ARMS
    from cst_ros.launch.graph import GRAPH, GRAPH_ARMS

    # "guarded" is no node of its own: fvi_transfer with guard.enabled
    assert GRAPH_ARMS == tuple(a for a in ARMS if a != "guarded")
    modes = {p.get("mode") for _, module, *_, p in GRAPH if module == "fvi_node"}
    assert modes == {"source", *GRAPH_ARMS}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, module: str, modules: set[str]):
    """The package modules that ``path`` imports anywhere (function-level imports too,
    not those under ``if TYPE_CHECKING:``, which never run)."""
    tree = ast.parse(path.read_text(), str(path))
    skipped = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            skipped.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            # `from a import b`: the module a.b if there is one, else a
            names = [
                f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names
            ]
        else:
            continue
        yield from (n for n in names if n in modules and n != module)


def test_no_import_cycle_runs_through_the_launch_or_the_bag_tools():
    paths = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {m: set(_imports(p, m, set(paths))) for m, p in paths.items()}
    # Tarjan's strongly connected components
    index, low, stack, on, cycles = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    sys.setrecursionlimit(10_000)
    for v in graph:
        if v not in index:
            visit(v)
    ours = [c for c in cycles if any(m.startswith(ACYCLIC) for m in c)]
    assert not ours, ours


def test_no_test_loads_a_bench():
    # benches may import test helpers and the package; tests do not import bench/ (by
    # name or by path: a string "bench" or "bench/....py" in code, not in a docstring)
    bench = re.compile(r"^bench$|^bench[/_]\w*\.py$")
    wrong = []
    for path in sorted((ROOT / "test").glob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        docstrings = {
            id(n.value)
            for n in ast.walk(tree)
            if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)
        }
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
                wrong += [f"{path.name}: imports {n}" for n in names if n.startswith("bench_")]
            elif (
                isinstance(node, ast.Constant)
                and isinstance(node.value, str)
                and id(node) not in docstrings
                and bench.match(node.value)
            ):
                wrong.append(f"{path.name}:{node.lineno}: names {node.value!r}")
    assert not wrong, wrong
