"""Nodes survive any message: regression tests for the crashing inputs of issue 8 and a fuzz
test that drives every subscribed topic of every node of a running graph.

One module-scoped graph (the 7 node processes, a small configuration, this run's
ROS_DOMAIN_ID); every test ends by checking that all processes are still running and
still answer valid queries with valid results, i.e. the last good state was kept.
"""

import copy
import json
import threading
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
hypothesis = pytest.importorskip("hypothesis", reason="hypothesis is not installed")

from common_helpers import Lines, write_params  # noqa: E402
from common_helpers import small_params as shared_small_params  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st
from rcl_interfaces.msg import (  # noqa: E402
    Parameter,
    ParameterEvent,  # noqa: E402
    ParameterType,
    ParameterValue,
)
from rcl_interfaces.srv import GetParameters, SetParameters  # noqa: E402
from rclpy.event_handler import PublisherEventCallbacks  # noqa: E402
from rclpy.qos import qos_profile_parameter_events  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from cst_ros.launch.graph import GRAPH, RESULTS, node_command  # noqa: E402
from cst_ros.ros.arrays import batch_to_msg  # noqa: E402
from cst_ros.ros.background import BackgroundNode  # noqa: E402
from cst_ros.ros.messages import latched_qos, reliable_qos  # noqa: E402
from cst_ros.ros.rpc import ArrayRpcClient, RpcError, rpc_qos  # noqa: E402
from cst_ros.ros.supervisor import Supervisor  # noqa: E402

N, SEED = 200, 5
A1, A2 = [-15.0, 0.0, 15.0], [-15.0, -10.0, 0.0, 10.0, 15.0]
FUZZ_EXAMPLES = 1500


def small_params():
    return shared_small_params(SEED, N, fvi_samples=300, n_starts=50, max_outer=3)


class Probe:
    """Test-side node in its own context: latched topics, publishers, service calls."""

    def __init__(self):
        self.background = BackgroundNode("_test_inputs_probe")
        self.node = self.background.node
        self.latest, self.cv = {}, threading.Condition()
        self.publishers, self.clients = {}, {}

    def latch(self, msg_type, topic, qos=None):
        def cb(msg):
            with self.cv:
                self.latest.setdefault(topic, []).append(msg)
                self.cv.notify_all()

        self.node.create_subscription(msg_type, topic, cb, qos or latched_qos())

    def wait(self, topic, timeout=20.0, where=lambda m: True):
        with self.cv:
            assert self.cv.wait_for(
                lambda: any(where(m) for m in self.latest.get(topic, [])), timeout
            ), f"no (matching) message on {topic}"
            return [m for m in self.latest[topic] if where(m)][-1]

    def publish(self, msg_type, topic, qos, msg, subscribers=1):
        """Publish once at least ``subscribers`` subscriptions have matched: a latched
        writer keeps only its last message, which a late reader would get alone."""
        key = (topic, msg_type)
        if key not in self.publishers:
            self.publishers[key] = self.node.create_publisher(
                msg_type,
                topic,
                qos,
                event_callbacks=PublisherEventCallbacks(matched=self._on_matched),
            )
        pub = self.publishers[key]
        with self.cv:
            assert self.cv.wait_for(lambda: pub.get_subscription_count() >= subscribers, 20), (
                f"{topic}: {pub.get_subscription_count()} of {subscribers} subscriptions matched"
            )
        pub.publish(msg)

    def _on_matched(self, _status):
        with self.cv:
            self.cv.notify_all()

    def call(self, srv_type, name, request, timeout=20.0):
        client = self.clients.get(name)
        if client is None:
            client = self.clients[name] = self.node.create_client(srv_type, name)
            assert client.wait_for_service(timeout_sec=timeout), f"service {name} not available"
        # A server can see a new client's request before its response writer has
        # matched the client's reader; that response is lost, so ask again.
        deadline = time.monotonic() + timeout
        self.attempts = 0
        while True:
            self.attempts += 1
            future = client.call_async(request)
            done = threading.Event()
            future.add_done_callback(lambda _f, ev=done: ev.set())
            if done.wait(min(5.0, max(0.0, deadline - time.monotonic()))):
                return future.result()
            client.remove_pending_request(future)
            assert time.monotonic() < deadline, f"no response from {name}"

    def barrier(self, node):
        """A service round trip through ``node``'s executor: what it received before has
        been taken (it lists subscriptions before services)."""
        return self.call(
            GetParameters, f"{node}/get_parameters", GetParameters.Request(names=["seed"])
        )

    def close(self):
        self.background.close()


@pytest.fixture(scope="module")
def params_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "small.yaml"
    write_params(path, small_params())
    return str(path)


@pytest.fixture(scope="module")
def graph(params_file):
    out = Lines()
    supervisor = Supervisor(output=out)
    probe = Probe()
    for topic in RESULTS.values():
        probe.latch(String, topic)
    for topic in ("/chi", "/pi_tr", "/source/fvi/psi"):
        probe.latch(Float64MultiArray, topic)
    for topic in ("/source/task_description", "/target/task_description"):
        probe.latch(String, topic)
    try:
        for name, module, ns, node, extra in GRAPH:
            supervisor.start(name, node_command(module, ns, node, params_file, extra))
        for topic in RESULTS.values():
            result = json.loads(probe.wait(topic, 180).data)
            assert "error" not in result, result
        yield supervisor, probe, out
    finally:
        probe.close()
        supervisor.stop()
        supervisor.close()


def real(probe, topic):
    """The graph's own message on a latched topic: the first one, not a test's."""
    probe.wait(topic)
    with probe.cv:
        return probe.latest[topic][0]


def assert_graph_healthy(graph):
    """Every process runs and answers a valid query with a valid result; no result
    was replaced by an error."""
    supervisor, probe, out = graph
    codes = supervisor.returncodes()
    assert all(c is None for c in codes.values()), (codes, out.text()[-3000:])
    for node in ("/fresh/mapper", "/fresh/transfer"):
        if node.split("/")[2] in {n.rsplit("_", 1)[-1] for n in codes if n.startswith("fresh")}:
            probe.barrier(node)
    with ArrayRpcClient("/source/model/request", "/source/model/reply") as c:
        assert c.query([[0.5, 0.0, 15.0]], timeout=20).shape == (1, 3)
    with ArrayRpcClient("/target/model/request", "/target/model/reply") as c:
        assert c.query([[0.5, 0.0, 0.2, 0.0, -10.0]], timeout=20).shape == (1, 5)
    with ArrayRpcClient("/chi/request", "/chi/reply") as c:
        s1 = c.query([[0.8, 0.5, 0.3, -0.2]], timeout=20)
        assert s1.shape == (1, 2) and np.isfinite(s1).all()
    with ArrayRpcClient("/pi_tr/request", "/pi_tr/reply") as c:
        a = c.query(np.random.default_rng(1).uniform(-1, 2, size=(50, 4)), timeout=20)
        assert a.shape == (50, 1) and set(a.ravel()) <= set(A2)
    for node in ("/source/fvi", "/target/fvi_transfer", "/target/fvi_no_transfer"):
        assert probe.barrier(node).values[0].integer_value == SEED
    with probe.cv:
        for topic in RESULTS.values():
            assert "error" not in json.loads(probe.latest[topic][-1].data), topic
    for bad in ("Traceback", "unexpected error", "internal error"):
        assert bad not in out.text(), out.text()[-3000:]


# -- the crashing messages of issue 8, one by one ---------------------------------------


def test_chi_with_a_list_as_source_space_is_rejected_and_transfer_keeps_pi_tr(graph):
    _, probe, out = graph
    msg = copy.deepcopy(real(probe, "/chi"))
    for d in msg.layout.dim:
        if d.label.startswith("source_space:"):
            d.label = "source_space:" + json.dumps(["x1", "v1"])
    probe.publish(Float64MultiArray, "/chi", latched_qos(), msg)
    assert out.wait_line(
        "transfer", "chi: rejected: chi message: tag source_space: expected an object"
    ), out.text()[-3000:]
    assert_graph_healthy(graph)


def test_description_with_a_number_as_state_names_is_rejected_and_the_good_one_kept(graph):
    _, probe, out = graph
    good = json.loads(real(probe, "/source/task_description").data)
    result_before = probe.wait(RESULTS["source"]).data
    bad = dict(good, state_names=5)
    probe.publish(String, "/source/task_description", latched_qos(), String(data=json.dumps(bad)))
    # a transitions batch right after it made the mapper die
    rows = np.array([[0.1, 0.2, 15.0, 0.3, 0.4]])
    probe.publish(
        Float64MultiArray,
        "/source/transitions",
        latched_qos(1000),
        batch_to_msg(rows, tags=["first_row:0", "total:1"]),
    )
    for process in ("mapper", "transfer", "source_fvi"):
        assert out.wait_line(
            process,
            "task_description: rejected: task description: "
            "'state_names' must be a list of strings, got 5",
        ), out.text()[-3000:]
    probe.barrier("/mapper")
    # transfer still holds the good description: a rebuild works
    rebuild = probe.call(Trigger, "/transfer/rebuild", Trigger.Request(), timeout=60)
    assert rebuild.success, rebuild.message
    assert probe.wait(RESULTS["source"]).data == result_before  # not replaced by an error
    assert_graph_healthy(graph)


@pytest.mark.parametrize("prefix, width", [("/pi_tr", 4), ("/chi", 4)])
def test_huge_finite_values_get_a_validation_error(graph, prefix, width):
    with ArrayRpcClient(f"{prefix}/request", f"{prefix}/reply") as c:
        with pytest.raises(RpcError, match="magnitude bound") as err:
            c.query(np.full((1, width), 1e308), timeout=20)
        assert "internal error" not in err.value.reason
    assert_graph_healthy(graph)


@pytest.mark.parametrize("u", [1e6, 7.0, 1e308])
def test_model_rpc_refuses_actions_outside_the_action_set(graph, u):
    with ArrayRpcClient("/target/model/request", "/target/model/reply") as c:
        with pytest.raises(RpcError, match="not in the action set|magnitude bound"):
            c.query([[0.5, 0.0, 0.2, 0.0, u]], timeout=20)
        assert c.query([[0.5, 0.0, 0.2, 0.0, 15.0]], timeout=20).shape == (1, 5)


def _rollout_head(**change):
    head = {"steps": 5, "features": "quadratic", "psi": [-1.0, 0.5, -0.2, 0.0, 0.3, 0.1, -0.4,
            0.0, 2.0], "gamma": None, "reply": "states"}  # fmt: skip
    head.update(change)
    return ("rollout:" + json.dumps(head),)


BAD_ROLLOUTS = [
    ((), 4, "expected one 'rollout:<json>' tag, got 0"),
    (("rollout:{not json",), 4, "is not JSON"),
    (_rollout_head(features="cubic"), 4, "unknown feature set 'cubic'"),
    (_rollout_head(psi=[1.0, 2.0]), 4, "psi: expected shape (9,), got (2,)"),
    (_rollout_head(psi=[float("nan")] * 9), 4, "psi must be finite"),  # JSON NaN
    (_rollout_head(steps=0), 4, "steps must be an integer"),
    (_rollout_head(steps=True), 4, "steps must be an integer"),
    (_rollout_head(gamma=1.5), 4, "gamma must be null or a number in [0, 1)"),
    (_rollout_head(reply="everything"), 4, "reply must be 'states', 'rewards' or 'samples'"),
    (("rollout:" + json.dumps({"steps": 3}),), 4, "must be an object with steps"),
    (_rollout_head(), 3, "expected start states of 4 columns, got 3"),
]


def test_the_rollout_rpc_equals_the_library_and_refuses_bad_requests(graph):
    from cst_ros.core.evaluation import rollout_rewards
    from cst_ros.core.features import Features
    from cst_ros.core.policies import GreedyPolicy, greedy_rollout_successors, rollout
    from cst_ros.core.tasks import make_system

    _, probe, _ = graph
    desc = json.loads(real(probe, "/target/task_description").data)
    system = make_system(desc["kind"], **desc["params"])
    psi = np.random.default_rng(3).normal(size=9)
    policy = GreedyPolicy(system, Features.for_system("quadratic", system), psi)
    starts = system.sample_states(np.random.default_rng(4), 40)
    states, actions = rollout(system, policy, starts, 7)
    rewards, first = rollout_rewards(system, policy, starts, 7)
    with ArrayRpcClient("/target/rollout/request", "/target/rollout/reply") as c:
        rows = c.query(starts, 20, _rollout_head(steps=7, psi=psi.tolist()), reply_rows=None)
        got = c.query(
            starts, 20, _rollout_head(steps=7, psi=psi.tolist(), reply="rewards"), reply_rows=None
        )
        samples = c.query(
            starts, 20, _rollout_head(steps=7, psi=psi.tolist(), reply="samples"), reply_rows=None
        )
        # bit for bit: the simulator runs the same core roll-out on the same system
        assert rows.shape == (8 * 40, 6) and got.shape == (9, 40)
        x = rows.reshape(8, 40, 6)
        assert np.array_equal(x[:, :, :4], states) and np.array_equal(x[:7, :, 4], actions)
        assert np.array_equal(got[2:], rewards) and np.array_equal(got[0], first)
        # Algorithm 4's re-sampling: the same rows, then the 5 actions' successors of each
        _, _, succ = greedy_rollout_successors(policy, starts, 7)
        assert samples.shape == (8 * 40, 6 + 5 * 4)
        assert np.array_equal(samples[:, :6], rows)
        y = samples[:, 6:].reshape(8, 40, 5, 4).transpose(0, 2, 1, 3)
        assert np.array_equal(y, succ)
        for tags, width, reason in BAD_ROLLOUTS:
            with pytest.raises(RpcError) as err:
                c.query(np.zeros((2, width)), 20, tags, reply_rows=None)
            assert reason in err.value.reason and "internal error" not in err.value.reason
    assert_graph_healthy(graph)


def test_one_param_set_gives_one_event_and_one_log_line(graph):
    _, probe, out = graph
    events = []
    got = threading.Event()

    def on_event(msg):
        if msg.node == "/target/simulator" and msg.changed_parameters:
            events.append(msg)
            got.set()

    probe.node.create_subscription(
        ParameterEvent, "/parameter_events", on_event, qos_profile_parameter_events
    )
    probe.barrier("/target/simulator")  # the subscription is matched by now, or soon
    for rate in (31.0, 32.0):
        got.clear()
        req = SetParameters.Request(
            parameters=[
                Parameter(
                    name="publish_rate",
                    value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=rate),
                )
            ]
        )
        res = probe.call(SetParameters, "/target/simulator/set_parameters", req)
        assert res.results[0].successful, res.results[0].reason
        assert out.wait_for(f"publish_rate set to {rate} Hz", timeout=20.0)
    assert got.wait(10)
    # the second change is logged, so the first one's copies would have been by now
    assert out.count("publish_rate set to 31.0 Hz") == 1
    assert out.count("publish_rate set to 32.0 Hz") == 1
    for msg in events:
        assert [p.name for p in msg.changed_parameters] == ["publish_rate"]


def test_autostart_false_logs_publishing_only_after_publishing(graph, params_file):
    supervisor, probe, out = graph
    ns = "/autostart_probe"
    supervisor.start(
        "autostart_probe",
        node_command(
            "simulator_node",
            ns,
            "simulator",
            params_file,
            {"role": "source", "autostart": "false", "live": "false", "publish_rate": 200.0},
        ),
    )
    res = probe.call(Trigger, f"{ns}/simulator/publish_transitions", Trigger.Request())
    # a retried call (first response lost or late on a loaded machine) was served twice:
    # only then may the node say "again"
    assert res.success and ("again" not in res.message or probe.attempts > 1), res.message
    assert out.wait_line("autostart_probe", f"published all {N} transitions")
    lines = out.lines("autostart_probe")
    assert sum("published all" in ln for ln in lines) == 1, lines
    res = probe.call(Trigger, f"{ns}/simulator/publish_transitions", Trigger.Request())
    assert res.success and "again" in res.message


@pytest.fixture(scope="module")
def fresh(graph, params_file):
    """A mapper and a transfer node in /fresh, with no simulator: nothing accepted yet."""
    supervisor, probe, _ = graph
    for name, module in (("fresh_mapper", "mapper_node"), ("fresh_transfer", "transfer_node")):
        supervisor.start(name, node_command(module, "/fresh", name.split("_")[1], params_file, {}))
    for node in ("/fresh/mapper", "/fresh/transfer"):
        probe.barrier(node)  # waits for the node's parameter service
    return "/fresh"


def test_a_fresh_mapper_refuses_the_bad_description_and_takes_the_good_one(graph, fresh):
    supervisor, probe, out = graph
    good = real(probe, "/source/task_description").data
    bad = json.dumps(dict(json.loads(good), state_names=5))
    rows = np.array([[0.1, 0.2, 15.0, 0.3, 0.4], [0.2, 0.1, 0.0, 0.25, 0.05]])
    probe.publish(
        String, "/fresh/source/task_description", latched_qos(), String(data=bad), subscribers=2
    )
    probe.publish(
        Float64MultiArray,
        "/fresh/source/transitions",
        latched_qos(1000),
        batch_to_msg(rows, tags=["first_row:0", "total:2"]),
    )
    # the latched writer holds the bad one until it is replaced: wait until it was seen
    assert out.wait_line("fresh_mapper", "'state_names' must be a list of strings, got 5")
    probe.publish(
        String, "/fresh/source/task_description", latched_qos(), String(data=good), subscribers=2
    )
    with ArrayRpcClient("/fresh/chi/request", "/fresh/chi/reply") as c:
        deadline = time.monotonic() + 20
        while True:  # the batch that waited for a description counts once the good one is in
            with pytest.raises(RpcError, match="not learned yet") as err:
                c.query([[0.0, 0.0, 0.0, 0.0]], timeout=20)
            if f"source 2/{N}" in err.value.reason or time.monotonic() > deadline:
                break
            probe.barrier("/fresh/mapper")
        assert f"source 2/{N}" in err.value.reason, err.value.reason
    msg = copy.deepcopy(real(probe, "/chi"))
    for d in msg.layout.dim:
        if d.label.startswith("source_space:"):
            d.label = "source_space:" + json.dumps(["x1", "v1"])
    probe.publish(Float64MultiArray, "/fresh/chi", latched_qos(), msg)
    probe.barrier("/fresh/transfer")
    with ArrayRpcClient("/fresh/pi_tr/request", "/fresh/pi_tr/reply") as c:
        # the good source description was taken, the bad chi was not
        with pytest.raises(
            RpcError,
            match=r"not built yet: waiting for \['target', 'chi', "
            r"'psi'\]",
        ):
            c.query([[0.0, 0.0, 0.0, 0.0]], timeout=20)
    codes = supervisor.returncodes()
    assert codes["fresh_mapper"] is None and codes["fresh_transfer"] is None


# -- fuzz ---------------------------------------------------------------------------------

# topic -> (type, QoS, the nodes that subscribe to it, the graph's topic whose message
# mutations start from)
TOPICS = {
    "/source/commands": ("f64", reliable_qos(10), ["/source/simulator"], None),
    "/target/commands": ("f64", reliable_qos(10), ["/target/simulator"], None),
    "/source/task_description": (
        "str",
        latched_qos(),
        ["/mapper", "/transfer", "/source/fvi"],
        "/source/task_description",
    ),
    "/target/task_description": (
        "str",
        latched_qos(),
        ["/mapper", "/transfer", "/target/fvi_transfer", "/target/fvi_no_transfer"],
        "/target/task_description",
    ),
    "/source/transitions": ("f64", latched_qos(1000), ["/mapper"], None),
    "/target/transitions": ("f64", latched_qos(1000), ["/mapper"], None),
    "/chi": ("f64", latched_qos(), ["/transfer"], "/chi"),
    "/source/fvi/psi": ("f64", latched_qos(), ["/transfer"], "/source/fvi/psi"),
    "/pi_tr": ("f64", latched_qos(), ["/target/fvi_transfer"], "/pi_tr"),
    "/source/model/request": ("f64", rpc_qos(), ["/source/simulator"], None),
    "/target/model/request": ("f64", rpc_qos(), ["/target/simulator"], None),
    "/chi/request": ("f64", rpc_qos(), ["/mapper"], None),
    "/pi_tr/request": ("f64", rpc_qos(), ["/transfer"], None),
}
# The same inputs of a mapper and a transfer node in /fresh that have accepted nothing yet:
# the first description they see is a fuzzed one. No Psi: with all four inputs valid the
# fresh transfer would build, and block on model RPCs no simulator answers (30 s timeout).
for _topic in (
    "/source/task_description",
    "/target/task_description",
    "/source/transitions",
    "/target/transitions",
    "/chi",
    "/chi/request",
    "/pi_tr/request",
):
    _kind, _qos, _nodes, _base = TOPICS[_topic]
    TOPICS["/fresh" + _topic] = (
        _kind,
        _qos,
        ["/fresh" + n for n in _nodes if n in ("/mapper", "/transfer")],
        _base,
    )

floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 1.0, -1.0, 15.0, -10.0, 1e6, 1e7, 1e308, -1e308, 5e-324]),
    st.floats(-3.0, 3.0),
)
json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False)
    | st.text(max_size=12),
    lambda kids: (
        st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids, max_size=5)
    ),
    max_leaves=12,
)
tag_labels = st.one_of(
    st.sampled_from(
        [
            "request_id:fuzz:1",
            "first_row:0",
            "first_row:-4",
            "first_row:1e9",
            "first_row:99999999999999999999",
            "total:5",
            "x_dim:4",
            "x_dim:0",
            "y_dim:2",
            "y_dim:-1",
            "features:quadratic",
            "features:nope",
            "ping",
            "pong",
            "error:x",
            "lwr:{}",
            'lwr:{"n_neighbors": 0, "bandwidth": null, "ridge": 0}',
            "source_space:[1]",
            'source_space:{"state_names": 5}',
            "target_space:null",
            "source_space:" + "[" * 5000,
            "mode:source",
            "action_set:[1]",
        ]
    ),
    st.text(max_size=30),
)
sizes = st.one_of(st.integers(0, 8), st.sampled_from([2**32 - 1, 2**31, 10**6 + 1, 5000]))


@st.composite
def raw_layouts(draw):
    """Anything a Float64MultiArray can hold: random labels, sizes, strides, offsets."""
    msg = Float64MultiArray()
    labels = ["batch", "dim", "BATCH", ""]
    msg.layout.dim = [
        MultiArrayDimension(
            label=draw(st.one_of(st.sampled_from(labels), tag_labels)),
            size=draw(sizes),
            stride=draw(sizes),
        )
        for _ in range(draw(st.integers(0, 5)))
    ]
    msg.layout.data_offset = draw(st.sampled_from([0, 0, 0, 1, 2**32 - 1]))
    msg.data = draw(st.lists(floats, max_size=40))
    return msg


@st.composite
def batches(draw, widths=(1, 2, 3, 4, 5, 6, 8, 9)):
    """A well-formed batch layout with random shape, values and tags: passes the layout
    check, so the nodes' own validation is exercised."""
    n = draw(st.integers(0, 6))
    d = draw(st.sampled_from(widths))
    values = draw(st.lists(st.one_of(floats, st.sampled_from(A2)), min_size=n * d, max_size=n * d))
    tags = draw(st.lists(tag_labels, max_size=4))
    return batch_to_msg(
        np.array(values, dtype=float).reshape(n, d),
        tags=tags,
        allow_empty=True,
        check_finite=False,
    )


@st.composite
def mutated(draw, base):
    """The graph's own message with its data or one tag replaced."""
    msg = copy.deepcopy(base)
    what = draw(st.sampled_from(["value", "tag", "drop_tag", "rows"]))
    if what == "value" and len(msg.data):
        data = np.array(msg.data)
        data[draw(st.integers(0, data.size - 1))] = draw(floats)
        msg.data = data.tolist()
    elif what == "tag" and len(msg.layout.dim) > 2:
        i = draw(st.integers(2, len(msg.layout.dim) - 1))
        key = msg.layout.dim[i].label.split(":", 1)[0]
        value = draw(st.one_of(json_values.map(json.dumps), st.text(max_size=20)))
        msg.layout.dim[i].label = f"{key}:{value}"
    elif what == "drop_tag" and len(msg.layout.dim) > 2:
        del msg.layout.dim[draw(st.integers(2, len(msg.layout.dim) - 1))]
    else:
        msg.layout.dim[0].size += 1
    return msg


@st.composite
def descriptions(draw, base):
    """Random JSON, text, or the graph's description with one field replaced/removed."""
    kind = draw(st.sampled_from(["field", "field", "field", "drop", "json", "text"]))
    d = json.loads(base)
    if kind == "field":
        d[draw(st.sampled_from(sorted(d)))] = draw(json_values)
    elif kind == "drop":
        del d[draw(st.sampled_from(sorted(d)))]
    elif kind == "json":
        return json.dumps(draw(json_values))
    else:
        return draw(st.one_of(st.text(max_size=50), st.just("[" * 100_000), st.just('{"a": NaN}')))
    return json.dumps(d)


@settings(
    max_examples=FUZZ_EXAMPLES,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=list(HealthCheck),
)
@given(data=st.data())
def test_fuzz_every_subscribed_topic(graph, fresh, data):
    supervisor, probe, out = graph
    topic = data.draw(st.sampled_from(sorted(TOPICS)), label="topic")
    kind, qos, nodes, base = TOPICS[topic]
    if kind == "str":
        msg = String(data=data.draw(descriptions(real(probe, base).data), label="text"))
        probe.publish(String, topic, qos, msg, subscribers=len(nodes))
    else:
        choices = [raw_layouts(), batches()]
        if base is not None:
            choices.append(mutated(real(probe, base)))
        msg = data.draw(st.one_of(*choices), label="message")
        if topic.endswith("/request") and data.draw(st.booleans(), label="with id"):
            msg.layout.dim.append(MultiArrayDimension(label="request_id:fuzz:7", size=1, stride=1))
        probe.publish(Float64MultiArray, topic, qos, msg, subscribers=len(nodes))
    for node in nodes:
        probe.barrier(node)
    codes = supervisor.returncodes()
    assert all(c is None for c in codes.values()), (topic, msg, codes, out.text()[-3000:])


def test_graph_is_healthy_after_the_fuzz(graph):
    assert_graph_healthy(graph)


# -- msg_docs against the running graph --------------------------------------------------

STANDARD_SERVICES = (
    "describe_parameters",
    "get_parameter_types",
    "get_parameters",
    "list_parameters",
    "set_parameters",
    "set_parameters_atomically",
    "get_type_description",
)
# published by `cst-ros launch` (the launch status only by a run on several hosts)
# not in this graph: the launch monitor's, and the controller's (started with --drive only)
LAUNCH_ONLY = {
    "/cst_ros/experiment",
    "/cst_ros/launch_status",
    "/target/controller/diagnostics",
    "/target/controller/drive",
}


def documented_interfaces():
    """(topics, services) of msg_docs/README.md's index: name -> type."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "msg_docs" / "README.md").read_text()
    index = text.split("## Index", 1)[1].split("\n\n", 2)[2].split("\n\n", 1)[0]
    topics, services, qos = {}, {}, {}
    for row in index.splitlines()[2:]:
        cells = [c.strip() for c in row.strip("|").split("|")]
        names = re.findall(r"`(/[^`]*)`", cells[0])
        (kind,) = re.findall(r"`([\w/]+)`", cells[1])
        if "<service>" in cells[0]:
            event_qos = cells[2]
            continue  # expanded below, one per service
        for name in names:
            (services if cells[2] == "service" else topics)[name] = kind
            qos[name] = cells[2]
    for name, kind in services.items():
        topics[f"{name}/_service_event"] = kind + "_Event"
        qos[f"{name}/_service_event"] = event_qos
    return topics, services, qos


def test_msg_docs_index_matches_the_running_graph(graph):
    _, probe, _ = graph
    topics, services, qos = documented_interfaces()
    assert len(topics) > 20 and len(services) == 10  # the parser found the table

    def ours(name):  # the graph's, not this module's extra nodes
        return not name.startswith(("/autostart_probe", "/fresh")) and name not in (
            "/rosout",
            "/parameter_events",
        )

    running = {n: t for n, t in probe.node.get_topic_names_and_types() if ours(n)}
    assert {n: [t] for n, t in topics.items() if n not in LAUNCH_ONLY} == running
    running = {
        n: t
        for n, t in probe.node.get_service_names_and_types()
        if ours(n) and n.rsplit("/", 1)[-1] not in STANDARD_SERVICES
    }
    assert {n: [t] for n, t in services.items()} == running


def test_msg_docs_qos_matches_every_publisher_of_the_running_graph(graph):
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    _, probe, _ = graph
    topics, _, qos = documented_interfaces()
    checked = 0
    for name in topics:
        want = (
            DurabilityPolicy.TRANSIENT_LOCAL
            if qos[name].startswith("latched")
            else DurabilityPolicy.VOLATILE
        )
        for info in probe.node.get_publishers_info_by_topic(name):
            if info.node_name.startswith("_test"):
                continue  # this module's own publishers
            assert info.qos_profile.reliability == ReliabilityPolicy.RELIABLE, (name, info)
            assert info.qos_profile.durability == want, (name, info.node_name, qos[name])
            checked += 1
    assert checked > 30


def test_the_wire_table_matches_every_publisher_of_the_running_graph(graph):
    """cst_ros/ros/messages.py's table, resolved for GRAPH, is what the nodes created:
    each name exists with the table's type, and every publisher has the table's reliability
    and durability (history and depth are not announced by DDS: the graph reports them as
    UNKNOWN / 0; test_msg_docs.py checks the profiles the table gives the nodes)."""
    from cst_ros.ros import messages

    _, probe, _ = graph
    running = dict(probe.node.get_topic_names_and_types())
    services = dict(probe.node.get_service_names_and_types())
    checked = 0
    for topic in messages.TOPICS:
        if topic.publishers == (messages.LAUNCH,):
            continue  # the `cst-ros launch` monitor is not part of this graph
        for name in messages.launched_names(topic, GRAPH):
            have = services if topic.is_service else running
            assert have.get(name) == [topic.type], (name, have.get(name))
            if topic.is_service:
                continue
            want = topic.profile(1 if topic.qos == "latched(depth)" else None)
            for info in probe.node.get_publishers_info_by_topic(name):
                if info.node_name.startswith("_test"):
                    continue  # this module's own publishers
                got = info.qos_profile
                assert (got.reliability, got.durability) == (want.reliability, want.durability), (
                    name,
                    info.node_name,
                )
                checked += 1
    assert checked > 30
