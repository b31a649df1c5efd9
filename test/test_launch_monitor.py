"""The launch's start gate waits for the recorder on every topic of the run, also on one
this process has not discovered yet (cst_ros.launch.monitor.Monitor.wait_recorded)."""

import types

import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from cst_ros.launch.monitor import Monitor  # noqa: E402


class _Graph:
    """The graph as the launch's node sees it: topic -> (publishers, subscriber nodes)."""

    def __init__(self, topics):
        self.topics = topics

    def get_topic_names_and_types(self):
        return [(t, ["std_msgs/msg/Float64MultiArray"]) for t in self.topics]

    def count_publishers(self, topic):
        return self.topics.get(topic, (0, ()))[0]

    def get_subscriptions_info_by_topic(self, topic):
        return [types.SimpleNamespace(node_name=n) for n in self.topics.get(topic, (0, ()))[1]]


def _monitor(topics, matched):
    return types.SimpleNamespace(node=_Graph(topics), matched=matched)


def test_a_reported_topic_the_graph_view_lacks_is_waited_for():
    topics = {"/source/model/request": (1, ("bag_recorder", "simulator"))}
    # the simulator reports its reply topic before this process discovered it
    matched = {"/source/simulator": {"/source/model/reply": 1}, "/source/fvi": {}}
    monitor = _monitor(topics, matched)
    nodes = ["/source/simulator", "/source/fvi"]
    missing = Monitor.wait_recorded(monitor, timeout=0.0, nodes=nodes)
    assert missing == ["/source/model/reply"]
    # without the reports it would have been let through
    assert Monitor.wait_recorded(monitor, timeout=0.0) == []
    topics["/source/model/reply"] = (1, ("_cst_rpc_client_1", "bag_recorder"))
    assert Monitor.wait_recorded(monitor, timeout=0.0, nodes=nodes) == []


def test_a_node_that_has_not_reported_is_waited_for():
    monitor = _monitor({}, {"/source/simulator": {}})
    missing = Monitor.wait_recorded(monitor, timeout=0.0, nodes=["/source/simulator", "/mapper"])
    assert missing == ["/mapper: no report yet"]


def _diag_monitor():
    m = types.SimpleNamespace(
        run_id="run-a", problems=[], foreign=[], diagnostics={}, lines=[], _changed=lambda: None
    )
    m.say = m.lines.append
    m._foreign = lambda line: Monitor._foreign(m, line)
    return m


def test_a_stage_that_failed_ends_the_launch_with_its_line():
    # issue 28, F10: the mapper's "learning chi failed" was a log line only, and the launch
    # waited for its timeout
    from cst_ros.ros.messages import encode_diagnostics

    m = _diag_monitor()
    reason = "beta1: no target transition lies within beta1=1e-09"
    line = f"learning chi failed: {reason}; call ~/learn to retry"
    failed = encode_diagnostics("cst_ros/mapper/chi", line, {"run_id": "run-a"}, error=True)
    Monitor._on_diag(m, "chi", "/chi/diagnostics", failed)
    # the node's retry is its own (by hand); the launch ends with the reason
    assert m.problems == [f"/chi/diagnostics: learning chi failed: {reason}"]
    assert m.diagnostics == {} and m.lines == [] and m.foreign == []
    ok = encode_diagnostics("cst_ros/mapper/chi", "chi learned", {"run_id": "run-a", "a": 1})
    Monitor._on_diag(m, "chi", "/chi/diagnostics", ok)
    assert m.diagnostics == {"chi": {"run_id": "run-a", "a": "1"}} and len(m.problems) == 1


def test_another_run_s_message_is_kept_for_the_report():
    # issue 28, F11: refused whenever it is seen, also after this run's last result
    from cst_ros.ros.messages import encode_diagnostics

    m = _diag_monitor()
    other = encode_diagnostics("cst_ros/mapper/chi", "chi learned", {"run_id": "run-b"})
    Monitor._on_diag(m, "chi", "/chi/diagnostics", other)
    assert len(m.foreign) == 1 and "diagnostics of run 'run-b'" in m.foreign[0]
    assert m.problems == m.foreign
