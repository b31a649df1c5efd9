"""The launch package's shape (issue 20): the node table costs no ROS import, one list
of arms, and no test that loads a bench (no import cycle: test_style)."""

import ast
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "cst_ros"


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


# (that no import cycle runs through the launch or the bag tools is test_style's
# test_no_package_module_is_on_an_import_cycle, for the whole package)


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
