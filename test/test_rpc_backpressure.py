"""Back-pressure of ArrayRpcServer: a full queue answers 'busy' at once, nothing is dropped
silently, and a flood of requests without an id logs one line, not one per message.

The server is test/ros_helpers/rpc_server.py in its own process; the test talks raw
topics, so it sees every single reply (ArrayRpcClient would hide the ids).
"""

import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from std_msgs.msg import Float64MultiArray  # noqa: E402

from cst_ros.ros.arrays import batch_to_msg, msg_tags  # noqa: E402
from cst_ros.ros.background import BackgroundNode  # noqa: E402
from cst_ros.ros.rpc import QUEUE_LIMIT, rpc_qos  # noqa: E402
from cst_ros.ros.supervisor import Supervisor  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SERVER = REPO / "test" / "ros_helpers" / "rpc_server.py"
NS = "/backpressure"


class Output:
    def __init__(self):
        self.text, self.cond = "", threading.Condition()

    def write(self, s):
        with self.cond:
            self.text += s
            self.cond.notify_all()

    def flush(self):
        pass

    def wait_for(self, needle, timeout=10.0):
        with self.cond:
            return self.cond.wait_for(lambda: needle in self.text, timeout)


class RawPeer:
    """Publishes raw requests, records every reply with its arrival time."""

    def __init__(self):
        self.bg = BackgroundNode("_test_backpressure")
        # deep enough for the whole burst: the test measures the server, not its own queues
        self.pub = self.bg.node.create_publisher(Float64MultiArray, f"{NS}/query", rpc_qos(1000))
        self.replies, self.cond = [], threading.Condition()
        self.bg.node.create_subscription(
            Float64MultiArray, f"{NS}/reply", self._on_reply, rpc_qos(1000)
        )

    def _on_reply(self, msg):
        with self.cond:
            self.replies.append((time.monotonic(), msg_tags(msg)))
            self.cond.notify_all()

    def send(self, states, request_id=None, extra=()):
        tags = ([request_id] if request_id else []) + list(extra)
        self.pub.publish(
            batch_to_msg(np.asarray(states, dtype=float), tags=tags, allow_empty=True)
        )

    def wait_replies(self, ids, timeout=20.0):
        ids = set(ids)
        with self.cond:
            assert self.cond.wait_for(
                lambda: ids <= {t[0] for _, t in self.replies if t}, timeout
            ), f"missing replies: {sorted(ids - {t[0] for _, t in self.replies if t})[:5]}"
            return [(at, tags) for at, tags in self.replies if tags and tags[0] in ids]

    def handshake(self, name, timeout=20.0):
        """Ping until the pong is back: both topics matched and the intake is through
        everything sent before (one subscription delivers in order)."""
        deadline = time.monotonic() + timeout
        i = 0
        while time.monotonic() < deadline:
            rid = f"request_id:{name}:{i}"
            self.send(np.empty((0, 0)), rid, ["ping"])
            with self.cond:
                if self.cond.wait_for(
                    lambda rid=rid: any(t and t[0] == rid for _, t in self.replies), 0.2
                ):
                    return
            i += 1
        raise AssertionError("no pong")

    def close(self):
        self.bg.close()


@pytest.fixture(scope="module")
def server():
    out = Output()
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(
            [str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        ),
    }
    supervisor = Supervisor(env=env, output=out)
    peer = RawPeer()
    try:
        supervisor.start(
            "echo",
            [sys.executable, str(SERVER), "--ros-args", "-r", f"__ns:={NS}", "-r", "__node:=echo"],
        )
        peer.handshake("hello")
        yield supervisor, peer, out
    finally:
        peer.close()
        supervisor.stop()
        supervisor.close()


def test_a_full_queue_answers_busy_at_once_and_every_request_gets_one_reply(server):
    supervisor, peer, _ = server
    peer.send([[-555.0, 2.0, 0.0, 0.0]], "request_id:bp:slow")  # the handler sleeps 2 s
    quick = [f"request_id:bp:{i}" for i in range(100)]
    for rid in quick:
        peer.send([[1.0, 2.0, 3.0, 4.0]], rid)
    replies = peer.wait_replies(quick + ["request_id:bp:slow"], timeout=30)
    assert len(replies) == 101  # exactly one reply each
    busy = [(at, tags) for at, tags in replies if any(t.startswith("error:busy:") for t in tags)]
    slow_done = next(at for at, tags in replies if tags[0] == "request_id:bp:slow")
    # at most DEPTH wait while one is being handled; the rest are told at once
    assert len(busy) >= 101 - (QUEUE_LIMIT + 1), len(busy)
    assert all(at < slow_done for at, _ in busy)
    answered = [tags for _, tags in replies if len(tags) == 1]
    assert len(answered) + len(busy) == 101  # the others got their results
    assert supervisor.returncodes()["echo"] is None


def test_without_overload_nobody_is_busy(server):
    _, peer, _ = server
    ids = [f"request_id:calm:{i}" for i in range(20)]
    for rid in ids:
        peer.send([[1.0, 0.0, 0.0, 0.0]], rid)
        peer.wait_replies([rid])
    assert not [t for _, t in peer.wait_replies(ids) if any(x.startswith("error:") for x in t)]


def test_requests_without_an_id_log_one_throttled_line(server):
    _, peer, out = server
    for _ in range(300):
        peer.send([[1.0, 2.0, 3.0, 4.0]])
    peer.handshake("after-flood")  # the intake has taken all 300 by now
    assert out.wait_for("dropped a request without")
    assert out.text.count("dropped a request without") == 1


def test_one_clients_flood_does_not_starve_another_client(server):
    _, peer, _ = server
    peer.send([[-555.0, 1.0, 0.0, 0.0]], "request_id:hog:slow")  # the handler sleeps 1 s
    flood = [f"request_id:hog:{i}" for i in range(100)]
    for rid in flood:
        peer.send([[1.0, 2.0, 3.0, 4.0]], rid)
    peer.send([[1.0, 1.0, 1.0, 1.0]], "request_id:other:0")
    replies = peer.wait_replies(["request_id:other:0", *flood, "request_id:hog:slow"], 30)
    other = next((at, tags) for at, tags in replies if tags[0] == "request_id:other:0")
    assert len(other[1]) == 1, other  # a result, not 'busy'
    served = sorted(at for at, tags in replies if tags[0] in flood and len(tags) == 1)
    # served in turn: behind at most one request of the flooding client
    assert len(served) >= QUEUE_LIMIT - 1 and other[0] <= served[1], (other[0], served[:3])


def test_a_client_with_retry_busy_waits_out_a_full_server(server):
    from cst_ros.ros.rpc import ALL_QUEUES, ArrayRpcClient, RpcError

    _, peer, _ = server
    many = ALL_QUEUES * QUEUE_LIMIT + 20  # one request from each of many callers: all full
    with ArrayRpcClient(f"{NS}/query", f"{NS}/reply", retry_busy=True) as patient:
        with ArrayRpcClient(f"{NS}/query", f"{NS}/reply") as impatient:
            patient.wait_for_server(20)
            impatient.wait_for_server(20)
            peer.send([[-555.0, 5.0, 0.0, 0.0]], "request_id:crowd:slow")  # 5 s: all full
            ids = [f"request_id:crowd{i}:0" for i in range(many)]
            for rid in ids:
                peer.send([[1.0, 2.0, 3.0, 4.0]], rid)
            peer.handshake("crowded")  # the intake has taken the crowd: every queue is full
            with pytest.raises(RpcError, match="busy"):
                impatient.query([[1.0, 0.0, 0.0, 0.0]], timeout=10)
            out = patient.query([[1.0, 0.0, 0.0, 0.0]], timeout=30)
            assert out.shape == (1, 5) and patient.busy_retries >= 1
            peer.wait_replies(ids, timeout=30)


def test_a_client_stopped_while_it_waits_does_not_blame_the_server(server, tmp_path):
    # the client's own process is frozen (SIGSTOP) past its timeout while the server
    # answers; after SIGCONT it takes the reply instead of timing out on a healthy server
    import signal
    import subprocess

    script = tmp_path / "client.py"
    script.write_text(
        "import sys\n"
        "from cst_ros.ros.rpc import ArrayRpcClient\n"
        f"with ArrayRpcClient('{NS}/query', '{NS}/reply') as c:\n"
        "    c.wait_for_server(20)\n"
        "    print('asking', flush=True)\n"
        "    out = c.query([[-555.0, 1.0, 0.0, 0.0]], timeout=8.0)\n"  # the handler: 1 s
        "    print('answered', out.shape, c.retries, flush=True)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, str(script)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        assert proc.stdout.readline().strip() == "asking"
        proc.send_signal(signal.SIGSTOP)
        time.sleep(10.0)  # past the query's 8 s timeout; the reply arrives meanwhile
        proc.send_signal(signal.SIGCONT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "answered (1, 5)" in out, out
