"""The node graph as separate OS processes, driven only through topics and services.

One module-scoped graph (7 node processes on this run's isolated ROS domain) runs the
whole pipeline on a small configuration; the tests then query it like a user would and
compare its numbers with the core library's for the same seed and parameters.
"""

import json
import subprocess
import sys
import threading

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from common_helpers import small_params as shared_small_params  # noqa: E402
from common_helpers import write_params  # noqa: E402
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from std_msgs.msg import Float64MultiArray, String  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from cst_ros.core import experiment  # noqa: E402
from cst_ros.core.experiment import run_seed  # noqa: E402
from cst_ros.launch.graph import GRAPH, RESULTS, node_command  # noqa: E402
from cst_ros.ros.background import BackgroundNode  # noqa: E402
from cst_ros.ros.messages import latched_qos  # noqa: E402
from cst_ros.ros.rpc import ArrayRpcClient, RpcError  # noqa: E402
from cst_ros.ros.supervisor import Supervisor, pick_domain_id  # noqa: E402

N, SEED = 300, 3
LEARNED_RESULT = "/target/fvi_learned/result"
LEARNED_OPTIONS = {"mode": "no_transfer", "model": "learned"}


def small_params():
    p = shared_small_params(SEED, N, fvi_samples=600, n_starts=100, max_outer=6)
    p["guard"]["enabled"] = True  # the transfer node runs the guarded arm
    p["mapping"]["subspace"] = "auto"  # the mapper finds the common subspace itself
    # process noise (0.25 % of the box per step): the simulator samples it, the FVI nodes'
    # roll-outs draw it from the library's streams
    p["target"]["system"]["process_noise"] = [0.01, 0.015, 0.01, 0.015]
    return p


class Probe:
    """A test-side rclpy node in its own context: latched results, services, parameters."""

    def __init__(self):
        self.background = BackgroundNode("_test_probe")
        self.node = self.background.node
        self.latest, self.cv = {}, threading.Condition()
        self.clients = {}

    def latch(self, msg_type, topic):
        def cb(msg):
            with self.cv:
                self.latest[topic] = msg
                self.cv.notify_all()

        self.node.create_subscription(msg_type, topic, cb, latched_qos())

    def wait(self, topic, timeout):
        with self.cv:
            assert self.cv.wait_for(lambda: topic in self.latest, timeout), (
                f"no message on {topic}"
            )
            return self.latest[topic]

    def client(self, srv_type, name):
        """The probe's client of ``name``, made once.  Made when the graph starts, not just
        before the call: a server drops its reply if it has not matched a brand-new
        client's reply reader within 100 ms (rmw_fastrtps), which a loaded machine misses
        (the launch monitor's start gate lost one so)."""
        if name not in self.clients:
            self.clients[name] = self.node.create_client(srv_type, name)
        return self.clients[name]

    def call(self, srv_type, name, request, timeout=10.0):
        client = self.client(srv_type, name)
        assert client.wait_for_service(timeout_sec=timeout), f"service {name} not available"
        future = client.call_async(request)
        done = threading.Event()
        future.add_done_callback(lambda _f: done.set())
        assert done.wait(timeout), f"no response from {name}"
        return future.result()

    def close(self):
        self.background.close()


@pytest.fixture(scope="module")
def params_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "small.yaml"
    write_params(path, small_params())
    return str(path)


@pytest.fixture(scope="module")
def graph(params_file):
    supervisor = Supervisor(output=open("/dev/null", "w"))
    probe = Probe()
    # one more target FVI node: the no-transfer arm planning on a learned model
    topics = {**RESULTS, "learned": LEARNED_RESULT}
    for topic in topics.values():
        probe.latch(String, topic)
    probe.latch(Float64MultiArray, "/chi")
    for srv_type, name in (
        (SetParameters, "/target/simulator/set_parameters"),
        (Trigger, "/mapper/learn"),
        (Trigger, "/transfer/rebuild"),
    ):
        probe.client(srv_type, name)
    learned = ("fvi_learned", "fvi_node", "/target", "fvi_learned", LEARNED_OPTIONS)
    try:
        for name, module, ns, node, extra in (*GRAPH, learned):
            supervisor.start(name, node_command(module, ns, node, params_file, extra))
        results = {k: json.loads(probe.wait(t, 180).data) for k, t in topics.items()}
        yield supervisor, probe, results
    finally:
        probe.close()
        supervisor.stop()
        supervisor.close()


def test_pipeline_reproduces_the_core_library(graph):
    _, _, results = graph
    core = {r["arm"]: r for r in run_seed(small_params(), SEED, [N])}
    # with guard.enabled the graph's transfer arm is the library's guarded arm
    graph_arm = {"transfer": "guarded", "no_transfer": "no_transfer", "uniform": "uniform"}
    for key in ("guard_accepted", "guard_score", "guard_pi_tr_reward", "guard_chose"):
        assert results["transfer"][key] == core["guarded"][key], key
    for arm in ("transfer", "no_transfer", "uniform"):
        got, want = results[arm], core[graph_arm[arm]]
        assert "error" not in got, got
        np.testing.assert_allclose(got["psi_alg4"], want["psi_alg4"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(got["psi_fixed"], want["psi_fixed"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(
            got["alg4_monitor_rewards"], want["alg4_monitor_rewards"], rtol=0, atol=1e-9
        )
        for k in ("fixed_final_reward", "alg4_final_reward", "alg4_iterations", "alg4_backups"):
            assert got[k] == pytest.approx(want[k], abs=1e-9), (arm, k)
        assert got["alg4_stop_reason"] == want["alg4_stop_reason"]
    # the launch's near-optimal rounds are the library's (seconds are wall times)
    from cst_ros.launch.report import arm_rows

    graph_rows = {r["arm"]: r for r in arm_rows(results, {})}
    for arm in ("transfer", "no_transfer", "uniform"):
        assert (
            graph_rows[arm]["alg4_rounds_to_near_optimal"]
            == core[graph_arm[arm]]["alg4_rounds_to_near_optimal"]
        ), arm
    assert results["source"]["source_final_reward"] == pytest.approx(
        core["transfer"]["source_final_reward"], abs=1e-9
    )


def test_mapper_found_the_libraries_common_subspace(graph):
    _, probe, _ = graph
    core = run_seed(small_params(), SEED, [N], arms=("transfer",))[0]
    tags = dict(d.label.split(":", 1) for d in probe.wait("/chi", 10).layout.dim[2:])
    for role in ("source", "target"):
        assert json.loads(tags[f"{role}_space"])["subspace"] == core[f"chi_{role}_subspace"]


def learned_target(setup, n, seed):
    """``learn_model`` on the n transitions the target simulator publishes: the
    ``chi_stream(seed, n, "target")`` ones."""
    S, A, S_next = setup.target.sample_transitions(experiment.chi_stream(seed, n, "target"), n)
    return experiment.learn_model(setup, S, A, S_next)


def test_fvi_on_a_learned_model_reproduces_the_library(graph):
    _, _, results = graph
    got = results["learned"]
    assert "error" not in got, got
    setup = experiment.Setup.from_config(small_params())
    want = experiment.run_arm(
        setup,
        experiment.random_prior(setup, N, SEED),
        N,
        SEED,
        setup.evaluation_starts(SEED),
        model=learned_target(setup, N, SEED),
    )
    np.testing.assert_allclose(got["psi_alg4"], want["psi_alg4"], rtol=0, atol=1e-9)
    for k in ("fixed_final_reward", "alg4_final_reward", "alg4_iterations"):
        assert got[k] == pytest.approx(want[k], abs=1e-9), k
    assert got["model"] == "learned" and results["no_transfer"]["model"] == "simulator"
    assert got["model_diagnostics"]["n_transitions"] == N


def test_fvi_runs_end_with_finite_psi_within_the_caps(graph):
    _, _, results = graph
    for arm in ("transfer", "no_transfer", "uniform"):
        r = results[arm]
        assert 1 <= r["alg4_iterations"] <= small_params()["fvi"]["max_outer"]
        assert np.all(np.isfinite(r["psi_alg4"]))
        assert r["fixed_iterations"] >= 1
    assert results["source"]["source_backups"] >= results["source"]["source_iterations"]


def test_chi_is_published_and_maps_a_target_state_to_a_plausible_source_state(graph):
    _, probe, _ = graph
    chi = probe.wait("/chi", 10)
    labels = [d.label for d in chi.layout.dim]
    assert labels[:2] == ["batch", "dim"] and any(t.startswith("source_space:") for t in labels)
    with ArrayRpcClient("/chi/request", "/chi/reply") as client:
        s2 = np.array([[0.8, 0.5, 0.3, -0.2], [1.5, -1.0, 1.0, 0.0]])
        s1 = client.query(s2, timeout=10)
    assert s1.shape == (2, 2)
    np.testing.assert_allclose(s1, s2[:, :2], atol=0.25)  # chi ~ the first mass's state


def test_pi_tr_answers_single_and_batch_queries_with_valid_actions(graph):
    actions = {-15.0, -10.0, 0.0, 10.0, 15.0}
    with ArrayRpcClient("/pi_tr/request", "/pi_tr/reply") as client:
        one = client.query([[1.0, 0.0, 1.0, 0.0]], timeout=10)
        batch = client.query(np.random.default_rng(0).uniform(-1, 3, size=(2000, 4)), timeout=10)
    assert one.shape == (1, 1) and batch.shape == (2000, 1)
    assert set(np.unique(batch)) <= actions and one[0, 0] in actions


@pytest.mark.parametrize(
    "bad, reason",
    [
        (np.zeros((3, 5)), "4 columns"),
        (np.array([[np.nan, 0.0, 0.0, 0.0]]), "NaN"),
        (np.zeros((0, 4)), "empty"),
    ],
)
def test_bad_queries_get_error_replies_and_the_node_keeps_serving(graph, bad, reason):
    with ArrayRpcClient("/pi_tr/request", "/pi_tr/reply") as client:
        with pytest.raises(RpcError, match=reason):
            client.query(bad, timeout=10)
        assert client.query([[0.0, 0.0, 0.0, 0.0]], timeout=10).shape == (1, 1)
    with ArrayRpcClient("/target/model/request", "/target/model/reply") as model:
        with pytest.raises(RpcError, match="5 columns"):
            model.query(np.zeros((2, 3)), timeout=10)
        assert model.query([[0.0, 0.0, 0.0, 0.0, 15.0]], timeout=10).shape == (1, 5)


def test_out_of_range_parameter_is_rejected_with_a_reason(graph):
    _, probe, _ = graph
    req = SetParameters.Request(
        parameters=[
            Parameter(
                name="publish_rate",
                value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=-5.0),
            )
        ]
    )
    res = probe.call(SetParameters, "/target/simulator/set_parameters", req)
    assert not res.results[0].successful and "publish_rate" in res.results[0].reason
    ok = SetParameters.Request(
        parameters=[
            Parameter(
                name="publish_rate",
                value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=20.0),
            )
        ]
    )
    assert probe.call(SetParameters, "/target/simulator/set_parameters", ok).results[0].successful


def test_learn_service_and_rebuild_service_answer(graph):
    _, probe, _ = graph
    learn = probe.call(Trigger, "/mapper/learn", Trigger.Request())
    assert learn.success and "matched_fraction" in json.loads(learn.message)
    rebuild = probe.call(Trigger, "/transfer/rebuild", Trigger.Request(), timeout=30)
    assert rebuild.success and json.loads(rebuild.message)["accepted"] > 0


def test_a_query_before_pi_tr_exists_is_refused_with_the_reason(params_file):
    # a domain of its own: the module's graph (with a built pi_tr) is still running
    supervisor = Supervisor(domain_id=pick_domain_id(), output=open("/dev/null", "w"))
    try:
        supervisor.start(
            "transfer", node_command("transfer_node", "/", "transfer", params_file, {})
        )
        with ArrayRpcClient(
            "/pi_tr/request", "/pi_tr/reply", domain_id=supervisor.domain_id
        ) as client:
            with pytest.raises(RpcError, match="not built yet"):
                client.query([[0.0, 0.0, 0.0, 0.0]], timeout=20)
        assert supervisor.returncodes()["transfer"] is None  # still running
    finally:
        supervisor.stop()
        supervisor.close()


def test_a_bad_start_up_parameter_stops_the_node_with_one_clear_line(params_file):
    cmd = node_command("mapper_node", "/", "mapper", params_file, {"mapping.beta1": -1.0})
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1
    assert "mapping.beta1" in out and "Traceback" not in out


def test_cst_ros_run_lists_nodes_and_rejects_unknown_ones():
    ok = subprocess.run(
        [sys.executable, "-m", "cst_ros.cli", "run", "--help"], capture_output=True, text=True
    )
    assert ok.returncode == 0 and "simulator_node" in ok.stdout
    bad = subprocess.run(
        [sys.executable, "-m", "cst_ros.cli", "run", "nope"], capture_output=True, text=True
    )
    assert bad.returncode == 2 and "unknown node" in bad.stderr


def test_remote_system_samples_the_simulators_noise_and_track_limits():
    from cst_ros.core.tasks import make_system
    from cst_ros.nodes.common import RemoteSystem

    cart = make_system("cartpole", process_noise=[0.0, 0.0, 0.05, 0.05])
    remote = RemoteSystem(cart.describe(), client=None)  # no query: add_noise is local
    near_the_end = cart.step(np.array([[0.1, 0.0, 2.39, 1.0]] * 50), np.full(50, 10.0))
    want = cart.add_noise(near_the_end.copy(), np.random.default_rng(0))
    got = remote.add_noise(near_the_end.copy(), np.random.default_rng(0))
    np.testing.assert_array_equal(got, want)
    assert np.all(np.abs(got[:, 2]) <= cart.x_limit)  # on the track, as the simulator's
