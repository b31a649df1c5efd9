"""ArrayRpcServer / ArrayRpcClient across processes, plus the batch wire layout.

The server is test/ros_helpers/rpc_server.py, started as its own process by
the Supervisor (own process group) and stopped by it with SIGINT at the end;
readiness is awaited through graph events, never fixed sleeps.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy cannot be imported (ROS 2 Python libs missing)")

from common_helpers import Lines  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from cst_ros.core._validation import as_batch  # noqa: E402
from cst_ros.core.closed_loop import state_from_joints  # noqa: E402
from cst_ros.core.tasks import make_system  # noqa: E402
from cst_ros.ros.arrays import (  # noqa: E402
    batch_to_msg,
    joint_state_msg,
    msg_tags,
    msg_to_batch,
)
from cst_ros.ros.rpc import ArrayRpcClient, RpcError  # noqa: E402
from cst_ros.ros.supervisor import Supervisor, process_alive  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SERVER = REPO / "test" / "ros_helpers" / "rpc_server.py"
NS = "/rpc_test"
NODE = f"{NS}/echo"
QUERY, REPLY = f"{NS}/query", f"{NS}/reply"


def expected(x, gain=2.0):
    x = np.asarray(x, dtype=float)
    return np.hstack([gain * x, x.sum(axis=1, keepdims=True)])


@pytest.fixture(scope="module")
def ros_node():
    """A node in a private context, spun by the test itself."""
    context = Context()
    rclpy.init(args=[], context=context)
    node = Node("rpc_test_caller", namespace=NS, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    yield node, executor
    executor.shutdown()
    node.destroy_node()
    context.try_shutdown()


@pytest.fixture(scope="module")
def server(ros_node):
    # Depends on ros_node only to create its DDS participant first: a new
    # participant may need up to one Fast DDS announcement period (3 s) to
    # discover the others, and this way that overlaps the server's start-up.
    out = Lines()
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(
            [str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        ),
    }
    supervisor = Supervisor(env=env, output=out, sigint_timeout=5.0)
    try:
        supervisor.start(
            "echo",
            [sys.executable, str(SERVER), "--ros-args", "-r", f"__ns:={NS}", "-r", "__node:=echo"],
        )
        supervisor.wait_for_graph(
            nodes=[NODE], topics=[QUERY, REPLY], services=[f"{NODE}/set_parameters"], timeout=15.0
        )
        yield supervisor, out
        codes = supervisor.stop()
        # run_node turns SIGINT into a clean exit: code 0, no traceback.
        assert codes == {"echo": 0}, out.text()
        assert "Traceback" not in out.text().split("simulated handler bug")[-1]
    finally:
        supervisor.close()


@pytest.fixture(scope="module")
def client(server):
    with ArrayRpcClient(QUERY, REPLY) as c:
        assert c.wait_for_server(timeout=10.0)
        yield c


# -- wire layout --------------------------------------------------------------


def test_batch_layout_round_trip():
    x = np.arange(12.0).reshape(3, 4)
    msg = batch_to_msg(x, tags=["request_id:abc:1"])
    dims = [(d.label, d.size, d.stride) for d in msg.layout.dim]
    assert dims == [("batch", 3, 12), ("dim", 4, 4), ("request_id:abc:1", 1, 1)]
    assert list(msg.data) == list(range(12))
    assert msg_tags(msg) == ["request_id:abc:1"]
    np.testing.assert_array_equal(msg_to_batch(msg, dim=4), x)


def test_batch_validation_messages():
    with pytest.raises(ValueError, match=r"expected shape \(n, 4\), got \(2, 3\)"):
        as_batch("states", np.zeros((2, 3)), 4)
    with pytest.raises(ValueError, match=r"single state"):
        as_batch("states", np.zeros(4))
    with pytest.raises(ValueError, match=r"rows 1\b.*finite"):
        batch_to_msg([[0.0, 1.0], [np.nan, 2.0]])
    with pytest.raises(ValueError, match="empty batch"):
        as_batch("states", np.zeros((0, 4)))
    msg = batch_to_msg(np.zeros((2, 2)))
    msg.layout.dim[0].size = 3
    with pytest.raises(ValueError, match=r"expected strides \(6, 2\)"):
        msg_to_batch(msg)


def test_a_joint_state_reads_back_as_the_controller_reads_it():
    # the simulator builds it with joint_state_msg, the controller reads it with
    # state_from_joints: joints by name, in any order
    system = make_system("double_mass")  # joints mass1 (x1, v1), mass2 (x2, v2)
    msg = joint_state_msg(["mass2", "mass1"], [0.3, 0.1], [0.4, 0.2])
    state = state_from_joints(system, msg.name, msg.position, msg.velocity)
    assert state.tolist() == [0.1, 0.2, 0.3, 0.4]
    with pytest.raises(ValueError, match=r"joint\(s\) \['mass2'\] missing"):
        state_from_joints(system, ["mass1"], msg.position[:1], msg.velocity[:1])
    with pytest.raises(ValueError, match=r"expected shape \(2,\)"):
        joint_state_msg(["cart", "pole"], [0.0])


# -- RPC ----------------------------------------------------------------------


def test_query(client):
    x = np.random.default_rng(0).normal(size=(5, 4))
    np.testing.assert_allclose(client.query(x), expected(x))


def test_concurrent_clients_threads_and_process(server, client):
    # A second OS process queries while several threads of this process do:
    # shared client, extra standalone clients, all with distinct inputs.
    script = (
        "import json, sys\n"
        "import numpy as np\n"
        "from cst_ros.ros.rpc import ArrayRpcClient\n"
        f"with ArrayRpcClient({QUERY!r}, {REPLY!r}) as c:\n"
        "    assert c.wait_for_server(10.0)\n"
        "    print(json.dumps([c.query(np.full((2, 4), 1000.0 + i), timeout=5.0).tolist()\n"
        "                      for i in range(30)]))\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script],
        env=server[0].env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        extra = [ArrayRpcClient(QUERY, REPLY) for _ in range(2)]
        errors = []

        def worker(c, base):
            try:
                for i in range(25):
                    x = np.full((1 + i % 3, 4), base + i) + np.arange(4)
                    np.testing.assert_allclose(c.query(x, timeout=5.0), expected(x))
            except Exception as exc:  # reported below, with the thread's base
                errors.append((base, repr(exc)))

        threads = [
            threading.Thread(target=worker, args=(c, 100.0 * k))
            for k, c in enumerate([client] * 4 + extra)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30.0)
        for c in extra:
            c.close()
        assert not errors
        out, err = proc.communicate(timeout=30.0)
        assert proc.returncode == 0, err
        for i, reply in enumerate(json.loads(out)):
            np.testing.assert_allclose(reply, expected(np.full((2, 4), 1000.0 + i)))
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.mark.parametrize(
    "states, reason",
    [
        (np.array([[0.0, np.nan, 1.0, 2.0]]), "NaN/inf"),
        (np.ones((2, 5)), r"expected shape \(n, 4\), got \(2, 5\)"),
        (np.ones((0, 4)), "empty batch"),
        (np.full((1, 4), -999.0), "internal error: RuntimeError: simulated handler bug"),
        (np.full((1, 4), -777.0), "internal error: handler result"),
    ],
)
def test_error_replies_and_server_keeps_serving(server, client, states, reason):
    with pytest.raises(RpcError, match=reason):
        client.query(states)
    x = np.ones((1, 4))
    np.testing.assert_allclose(client.query(x), expected(x))


def test_bad_input_is_logged(server, client):
    with pytest.raises(RpcError):
        client.query(np.ones((1, 7)))
    assert server[1].wait_for("rejected request"), server[1].text()
    assert server[1].wait_for("got (1, 7)")


def test_client_rejects_non_2d_locally(client):
    with pytest.raises(ValueError, match="single state"):
        client.query(np.ones(4))


def test_timeout_without_server():
    with ArrayRpcClient("/rpc_test/nobody/query", "/rpc_test/nobody/reply") as c:
        start = time.monotonic()
        assert not c.wait_for_server(timeout=0.3)
        with pytest.raises(TimeoutError, match="no ArrayRpcServer answered"):
            c.query(np.ones((1, 4)), timeout=0.3)
        assert time.monotonic() - start < 2.0


def test_client_in_node_callback_single_threaded(server, ros_node):
    # query() blocks inside a callback of a single-threaded executor: the
    # client's own thread must still deliver the reply.
    node, executor = ros_node
    rpc = ArrayRpcClient("query", "reply", node=node)  # relative: resolved in /rpc_test
    assert rpc.request_topic == QUERY
    result = {}

    def on_timer():
        timer.cancel()
        try:
            result["value"] = rpc.query(np.ones((2, 4)), timeout=5.0)
        except Exception as exc:
            result["value"] = exc

    timer = node.create_timer(0.001, on_timer)
    deadline = time.monotonic() + 10.0
    while "value" not in result and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.5)
    rpc.close()
    assert not isinstance(result.get("value"), Exception), result
    np.testing.assert_allclose(result["value"], expected(np.ones((2, 4))))


def test_server_parameters_remote(server, client, ros_node):
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    node, executor = ros_node
    cli = node.create_client(SetParameters, f"{NODE}/set_parameters")
    assert cli.wait_for_service(timeout_sec=10.0)

    def set_param(name, value):
        req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        # a server drops its reply if it has not matched a brand-new client's reply reader
        # within 100 ms (rmw_fastrtps); setting a value is idempotent, so a request whose
        # reply was lost so is sent once more
        for _ in range(2):
            future = cli.call_async(req)
            executor.spin_until_future_complete(future, timeout_sec=5.0)
            if future.done():
                break
            cli.remove_pending_request(future)
        assert future.done()
        return future.result().results[0]

    bad = set_param("gain", 20.0)
    assert not bad.successful and "out of range" in bad.reason
    assert server[1].wait_for("parameter 'gain': 20.0 out of range [0.0, 10.0]")
    bad = set_param("mode", "fancy")
    assert not bad.successful and "not one of ['normal', 'strict']" in bad.reason
    assert not set_param("label", "other").successful
    assert set_param("gain", 3.0).successful
    x = np.ones((1, 4))
    np.testing.assert_allclose(client.query(x), expected(x, gain=3.0))
    assert set_param("gain", 2.0).successful


# -- supervisor -----------------------------------------------------------------


def _gone(pid):
    return not process_alive(pid)  # a zombie (dead, not reaped) counts as gone


def test_supervisor_escalates_and_leaves_no_orphans():
    # The node ignores SIGINT (so SIGTERM must follow) and leaves behind a
    # grandchild that ignores SIGINT and SIGTERM (so the group SIGKILL must
    # reach it after the node itself is gone).
    stubborn = (
        "import signal, subprocess, sys, time\n"
        "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
        'child = subprocess.Popen([sys.executable, "-c", "import signal, time; '
        "signal.signal(signal.SIGINT, signal.SIG_IGN); "
        'signal.signal(signal.SIGTERM, signal.SIG_IGN); time.sleep(60)"])\n'
        'print("grandchild", child.pid, flush=True)\n'
        "time.sleep(60)\n"
    )
    out = Lines()
    with Supervisor(output=out, sigint_timeout=0.3, sigterm_timeout=2.0) as supervisor:
        proc = supervisor.start("stubborn", [sys.executable, "-c", stubborn])
        assert out.wait_for("[stubborn] grandchild ", timeout=10.0), out.text()
        grandchild = int(out.text().split("[stubborn] grandchild ")[1].split()[0])
        start = time.monotonic()
        codes = supervisor.stop()
        assert codes == {"stubborn": -signal.SIGTERM}
        assert time.monotonic() - start < 2.0
        assert "still running: sending SIGTERM" in out.text()
    assert _gone(proc.pid) and _gone(grandchild)
