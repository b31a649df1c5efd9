"""ArrayRpcClient resends an unanswered request with the same request id."""

import uuid

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from std_msgs.msg import Float64MultiArray  # noqa: E402

from cst_ros.ros.arrays import batch_to_msg, msg_tags, msg_to_batch  # noqa: E402
from cst_ros.ros.background import BackgroundNode  # noqa: E402
from cst_ros.ros.rpc import ArrayRpcClient, rpc_qos  # noqa: E402


class _ForgetfulServer:
    """Answers pings, drops the first copy of every request, answers the repeats (x2)."""

    def __init__(self, prefix):
        self.background = BackgroundNode(f"_test_forgetful_{uuid.uuid4().hex[:8]}")
        node = self.background.node
        self.seen = {}
        self.pub = node.create_publisher(Float64MultiArray, prefix + "/reply", rpc_qos())
        node.create_subscription(Float64MultiArray, prefix + "/request", self._on, rpc_qos())

    def _on(self, msg):
        tags = msg_tags(msg)
        request_id = next(t for t in tags if t.startswith("request_id:"))
        if "ping" in tags:
            self.pub.publish(
                batch_to_msg(np.empty((0, 0)), tags=[request_id, "pong"], allow_empty=True)
            )
            return
        self.seen[request_id] = self.seen.get(request_id, 0) + 1
        if self.seen[request_id] > 1:
            self.pub.publish(batch_to_msg(2.0 * msg_to_batch(msg), tags=[request_id]))

    def close(self):
        self.background.close()


def test_a_lost_request_is_sent_again_with_the_same_id():
    prefix = f"/test_retry_{uuid.uuid4().hex[:8]}"
    server = _ForgetfulServer(prefix)
    try:
        with ArrayRpcClient(prefix + "/request", prefix + "/reply", retry=0.3) as client:
            out = client.query([[1.0, 2.0]], timeout=10.0)
            assert client.retries == 1
    finally:
        server.close()
    np.testing.assert_array_equal(out, [[2.0, 4.0]])
    assert list(server.seen.values()) == [2]  # one request id, received twice


def test_without_retry_the_query_times_out():
    prefix = f"/test_retry_{uuid.uuid4().hex[:8]}"
    server = _ForgetfulServer(prefix)
    try:
        with ArrayRpcClient(prefix + "/request", prefix + "/reply", retry=0) as client:
            with pytest.raises(TimeoutError):
                client.query([[1.0, 2.0]], timeout=1.0)
            assert client.retries == 0
    finally:
        server.close()
