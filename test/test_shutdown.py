"""The shutdown bounds stay in their order, and the stoppers' grace is the one named.

A node's stop (final acknowledgements, the watchdog, faulthandler's hard limit) must end
before whoever sent SIGINT escalates: the supervisor (`cst-ros launch`) and `ros2 launch`.
"""

import ast
import inspect
import re
from pathlib import Path

import pytest

from cst_ros.ros import shutdown

ROOT = Path(__file__).resolve().parents[1]


def test_the_bounds_are_in_order():
    s = shutdown
    assert s.HEARTBEAT_S < s.FINAL_ACK_S < s.WATCHDOG_S < s.HARD_LIMIT_S
    assert s.HARD_LIMIT_S + s.SPIN_PERIOD_S < s.SIGINT_GRACE_S
    assert s.PROMPT_ACK_S < s.FINAL_ACK_S
    shutdown.check_order()


@pytest.mark.parametrize(
    "change",
    [
        {"FINAL_ACK_S": 4.5},  # past the watchdog
        {"HARD_LIMIT_S": 4.9},  # + the spin period reaches the grace
        {"SIGINT_GRACE_S": 4.0},
        {"FINAL_ACK_S": 2.0},  # no repair round (a heartbeat) fits
    ],
)
def test_a_bound_out_of_order_is_named(monkeypatch, change):
    for name, value in change.items():
        monkeypatch.setattr(shutdown, name, value)
    with pytest.raises(ValueError, match="shutdown bounds"):
        shutdown.check_order()


def test_the_supervisor_waits_the_grace_after_sigint():
    from cst_ros.ros.supervisor import Supervisor

    default = inspect.signature(Supervisor).parameters["sigint_timeout"].default
    assert default == shutdown.SIGINT_GRACE_S


def test_the_node_and_the_sent_counts_use_the_named_bounds():
    from cst_ros.ros import runner, sent

    final = inspect.signature(sent.SentReporter.final).parameters["timeout"].default
    assert final == shutdown.FINAL_ACK_S
    # runner takes every bound from cst_ros.ros.shutdown: no literal of its own
    used = {
        n.id
        for n in ast.walk(ast.parse(Path(runner.__file__).read_text()))
        if isinstance(n, ast.Name)
    }
    names = {"FINAL_ACK_S", "PROMPT_ACK_S", "WATCHDOG_S", "HARD_LIMIT_S", "SPIN_PERIOD_S"}
    assert names <= used


def test_the_ros2_launch_file_gives_its_nodes_the_grace():
    """launch/cst_ros.launch.py passes sigterm_timeout=str(SIGINT_GRACE_S) to every Node
    (`ros2 launch` escalates SIGINT -> SIGTERM after it)."""
    tree = ast.parse((ROOT / "launch" / "cst_ros.launch.py").read_text())
    nodes = [
        n
        for n in ast.walk(tree)
        if isinstance(n, ast.Call) and getattr(n.func, "id", None) == "Node"
    ]
    assert nodes
    for call in nodes:
        given = {k.arg: ast.unparse(k.value) for k in call.keywords}
        assert given.get("sigterm_timeout") == "str(SIGINT_GRACE_S)", given


def test_ros2_launch_default_grace_is_the_same_where_installed():
    """Where the real ROS 2 CLI is installed, its own default equals the named grace too
    (a launch file without the argument would get it)."""
    from common_helpers import ros2cli_venv

    venv = ros2cli_venv()
    for path in Path(venv).glob("lib/python3*/site-packages/launch/actions/execute_local.py"):
        m = re.search(r"'sigterm_timeout', default=([0-9.]+)", path.read_text())
        if m:
            assert float(m.group(1)) == shutdown.SIGINT_GRACE_S
            return
    pytest.skip("launch's execute_local.py not found in the ROS 2 CLI's venv")


# -- the DDS teardown's known hang ends the process with code 0, a hang before it with 1 ----
@pytest.mark.parametrize(
    "where, code, said",
    [
        ("teardown", 0, "the DDS teardown did not end within"),
        ("before", 1, "most recent call first"),  # faulthandler's stacks
    ],
)
def test_a_stop_stuck_in_c_ends_within_the_hard_limit(where, code, said):
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    import sys

    from common_helpers import Lines

    from cst_ros.ros.supervisor import Supervisor

    node = ROOT / "test" / "ros_helpers" / "hung_teardown_node.py"
    out = Lines()
    with Supervisor(output=out) as sup:
        extra = ["--before"] if where == "before" else []
        sup.start("hung", [sys.executable, str(node), *extra])
        assert out.wait_line("hung", "up", timeout=60), out.text()
        # SIGINT, and SIGTERM only after the grace: the process must leave on its own
        codes = sup.stop(["hung"])
    assert codes == {"hung": code}, out.text()
    assert said in out.text(), out.text()
