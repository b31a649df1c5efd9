"""The node base class: what publish_on sends is counted, rclpy is left as it is, a bad
input is one log line."""

import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.context import Context  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.publisher import Publisher  # noqa: E402
from std_msgs.msg import String  # noqa: E402

from cst_ros.ros import messages, sent  # noqa: E402
from cst_ros.ros.node import CstNode  # noqa: E402


@pytest.fixture
def node():
    context = Context()
    rclpy.init(args=[], context=context)
    made = CstNode("cst_node_test", context=context, start_parameter_services=False)
    yield made
    made.destroy_node()
    context.try_shutdown()


def test_publish_on_counts_and_rclpy_is_not_patched(node):
    before = sent.counts().get("/cst_node_test/progress", (0, 0))[0]
    pub = node.publish_on(messages.PROGRESS)
    assert pub.topic_name == "/cst_node_test/progress"
    pub.publish(String(data="{}"))
    pub.publish(String(data="{}"))
    assert sent.counts()["/cst_node_test/progress"][0] == before + 2
    assert "/cst_node_test/progress" in sent.matched()
    # rclpy's own classes are untouched: a plain publisher is not counted
    assert Publisher.publish.__module__ == "rclpy.publisher"
    assert Node.create_publisher.__module__ == "rclpy.node"
    raw = node.create_publisher(String, "uncounted", 10)
    raw.publish(String(data="x"))
    assert "/uncounted" not in sent.counts()


def test_a_rejected_input_is_logged_not_raised(node):
    seen = []

    def bad(msg):
        seen.append(msg)
        raise ValueError("no good")

    def bug(msg):
        raise RuntimeError("a bug")

    node.guarded("in", bad)("m")  # neither escapes: the executor would stop the node
    node.guarded("in2", bug)("m")
    assert seen == ["m"]


def test_trigger_services_are_trigger_services():
    for service in messages.TRIGGERS:
        assert isinstance(service, messages.TriggerService)
        assert service.msg_type.__name__ == "Trigger" and service.is_service
    assert all(not t.is_service for t in messages.TOPICS if isinstance(t, messages.Topic))
    assert {s.name for s in (messages.MODEL, messages.ROLLOUT)} == {"model", "rollout"}
    assert isinstance(messages.MODEL, messages.ArrayRpc)
