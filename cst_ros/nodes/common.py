"""What the cst_ros nodes share: parameter specs, the input guard, remote models.

The nodes hold no physics of their own except the simulator: every other node sees a
task through ``RemoteSystem``, a core ``System`` whose one-step integration and reward
are answered by the simulator's model RPC.  The core algorithms therefore run
unchanged inside the nodes, and a node pipeline reproduces the core library's numbers
for the same seed and parameters.
"""

import json
import traceback
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from rclpy.node import Node

from cst_ros.core.config import unflatten
from cst_ros.core.experiment import STOP_TESTS, Setup
from cst_ros.core.features import FEATURE_SETS
from cst_ros.core.fitted_value_iteration import SAMPLE_HANDLING
from cst_ros.core.systems import System
from cst_ros.ros import messages
from cst_ros.ros.params import Param
from cst_ros.ros.throttle import ThrottledLog

# Topic names, types and QoS are in cst_ros.ros.messages (the wire protocol).
RPC_TIMEOUT = 30.0  # s; a batch of 10^5 model steps stays far below it


# -- parameters of the experiment (same names as in config/*.yaml) ----------------------
# All are read-only: a run uses one value throughout, so a change would be accepted and
# silently ignored; rcl rejects set requests on read-only parameters with a reason.
_POS = (1e-12, 1e12)


def fixed(*args, **kwargs):
    """A read-only Param."""
    return Param(*args, read_only=True, **kwargs)


EXPERIMENT_PARAMS = [
    fixed("experiment", "mass_spring", "experiment name (label only)"),
    fixed("seed", 0, "seed of every random stream of the run", range=(0, 2**31 - 1)),
    fixed(
        "samples", 1000, "n: target samples (n1 = n2 = m = f = n, Table 1)", range=(1, 10_000_000)
    ),
    fixed("gamma", 0.8, "discount of Algorithms 1 and 4", range=(0.0, 0.999999)),
    # copied into every result and diagnostics message, so `cst-ros launch` can tell its own
    # run's results from those of another launch sharing the ROS domain
    fixed("run_id", "", "id of the launch this node belongs to (label only)"),
]
MAPPING_PARAMS = [
    fixed(
        "mapping.beta1", 0.9, "Algorithm 2 pattern distance threshold [subspace units]", range=_POS
    ),
    fixed("mapping.scale_subspace", False, "divide patterns by their std before matching"),
    fixed("mapping.use_successors", True, "train chi on matched successor pairs too"),
    fixed("mapping.n_neighbors", 16, "LWR neighbours of chi", range=(1, 10_000)),
]
TRANSFER_PARAMS = [
    fixed(
        "transfer.beta2",
        1.5,
        "Algorithm 3 successor distance threshold [source units]",
        range=_POS,
    ),
    fixed("transfer.n_neighbors", 16, "LWR neighbours of pi_tr", range=(1, 10_000)),
]
FVI_PARAMS = [
    fixed("fvi.tol", 1e-4, "backup convergence: max|dPsi| <= tol max(1, max|Psi|)", range=_POS),
    fixed("fvi.max_iter", 200, "backups per fit", range=(1, 1_000_000)),
    fixed(
        "fvi.rollout_length",
        20,
        "states per roll-out when sampling by a policy",
        range=(1, 100_000),
    ),
    fixed("fvi.outer_tol", 2e-2, "Algorithm 4 re-sampling convergence", range=_POS),
    fixed("fvi.max_outer", 30, "Algorithm 4 cap on re-sampling rounds", range=(1, 100_000)),
    fixed(
        "fvi.sample_handling",
        "accumulate",
        "Algorithm 4 fits the newest samples (replace) or the union of every round's (accumulate)",
        choices=SAMPLE_HANDLING,
    ),
    fixed(
        "fvi.stop",
        "policy",
        "Algorithm 4 stop tests: psi; policy (also changed actions); "
        "policy_or_reward (also a stable monitor reward)",
        choices=STOP_TESTS,
    ),
    fixed(
        "fvi.policy_tol",
        0.02,
        "policy test: share of changed greedy actions on the monitor",
        range=(0.0, 1.0),
    ),
    fixed(
        "fvi.reward_tol",
        0.1,
        "policy_or_reward: change of the monitor reward [reward units]",
        range=(0.0, 1e12),
    ),
    fixed(
        "fvi.patience",
        2,
        "policy test: settled rounds in a row that stop Algorithm 4",
        range=(1, 100_000),
    ),
    fixed(
        "evaluation.monitor_starts",
        200,
        "fixed states watched after every round",
        range=(1, 10_000_000),
    ),
    fixed("evaluation.n_starts", 1000, "evaluation start states", range=(1, 10_000_000)),
    fixed("evaluation.horizon", 50, "evaluation horizon [control steps]", range=(1, 1_000_000)),
    fixed("source.fvi_samples", 5000, "f of the source-task FVI", range=(1, 10_000_000)),
    fixed(
        "source.sample_handling",
        "replace",
        "pi1*'s Algorithm 4 sample handling",
        choices=SAMPLE_HANDLING,
    ),
    fixed("source.stop", "psi", "pi1*'s Algorithm 4 stop tests", choices=STOP_TESTS),
]


def role_params(role):
    """Subspace and feature parameters of one task ('source' or 'target')."""
    return [
        fixed(f"{role}.subspace", ["x1", "v1"], "common-subspace variables of this task"),
        fixed(
            f"{role}.features",
            "quadratic",
            "feature set of V = Psi^T Phi(s)",
            choices=FEATURE_SETS,
        ),
    ]


def introspect(node: Node, service: Any) -> Any:
    """Publish the service's requests and responses on <service>/_service_event, so a bag
    records service traffic too (rcl service introspection, Jazzy)."""
    from rclpy.service_introspection import ServiceIntrospectionState

    service.configure_introspection(
        node.get_clock(),
        messages.SERVICE_EVENT.profile(),
        ServiceIntrospectionState.CONTENTS,
    )
    return service


class Diagnostics:
    """One diagnostic status, latched on ``topic`` (a :mod:`cst_ros.ros.messages` Topic)
    and also sent on /diagnostics."""

    def __init__(self, node: Node, topic: messages.Topic, name: str):
        self.node, self.name = node, name
        self.latched = node.create_publisher(topic.msg_type, topic.name, topic.profile())
        self.aggregate = node.create_publisher(
            messages.DIAGNOSTICS.msg_type,
            messages.DIAGNOSTICS.name,
            messages.DIAGNOSTICS.profile(),
        )

    def publish(self, message: str, values: Mapping[str, Any]) -> None:
        """An OK status with ``values`` (dict) as key/value strings."""
        if self.node.has_parameter("run_id"):
            values = {**values, "run_id": self.node.get_parameter("run_id").value}
        arr = messages.encode_diagnostics(
            self.name, message, values, stamp=self.node.get_clock().now().to_msg()
        )
        self.latched.publish(arr)
        self.aggregate.publish(arr)


def trigger_reply(node: Node, what: str, action: Callable[[], dict], resp: Any) -> Any:
    """Fill a std_srvs/Trigger response from ``action()`` (a dict, sent as JSON); a failure
    is a reply with the reason and a log line, never a crash of the node."""
    try:
        resp.message = json.dumps(action())
        resp.success = True
    except Exception as exc:  # noqa: BLE001 - any failure becomes the reply's reason
        node.get_logger().warning(f"{what}: {exc}")
        resp.success, resp.message = False, str(exc)
    return resp


def make_setup(values, source=None, target=None, source_space=None, target_space=None):
    """A core ``Setup`` from flat parameter values and (remote) systems or spaces."""
    params = unflatten(values)
    if source is not None:
        source_space = source.space(values.get("source.subspace", ()))
    if target is not None:
        target_space = target.space(values.get("target.subspace", ()))
    return Setup(
        values.get("experiment", "experiment"), params, source, target, source_space, target_space
    )


# -- what a node receives ----------------------------------------------------------------
# A callback validates the whole message (the decoders of cst_ros.ros.messages) before it
# touches state; what fails is logged (throttled per topic) and the node keeps its last
# good state.
MAX_EARLY_BATCHES = 1000  # batches held while their task description is missing


def guarded(node: Node, what: str, callback: Callable[[Any], None]) -> Callable[[Any], None]:
    """``callback(msg)`` behind the node's last line of defence.

    Callbacks validate explicitly and raise ``ValueError`` with a reason; that becomes
    one log line per ``what`` and period (cst_ros.ros.throttle). Any other exception is
    a bug, logged with its traceback the same way: the executor would otherwise stop the
    node (run_node lets callback exceptions propagate).
    """
    log = getattr(node, "_cst_input_log", None)
    if log is None:
        log = node._cst_input_log = ThrottledLog(node.get_logger())

    def cb(msg):
        try:
            callback(msg)
        except ValueError as exc:
            log.error(what, f"{what}: rejected: {exc}")
        except Exception:  # noqa: BLE001 - last line of defence, see the docstring
            log.error(
                what + "#bug",
                f"{what}: unexpected error, message ignored:\n{traceback.format_exc().rstrip()}",
            )

    return cb


class RemoteSystem(System):
    """A core System whose dynamics and reward are the simulator node's model RPC.

    ``client`` is a ``cst_ros.ros.rpc.ArrayRpcClient`` on the simulator's
    ``model/request`` -> ``model/reply``: rows [s, a] -> [s', R(s)].
    """

    def __init__(self, description: Mapping, client: Any, timeout: float = RPC_TIMEOUT):
        self.kind = description["kind"]
        self.state_names = tuple(description["state_names"])
        self.state_units = tuple(description.get("state_units", ()))
        self.angle_names = tuple(description["angle_names"])
        self.description = description
        super().__init__(
            description["actions"],
            description["dt"],
            description.get("substeps", 1),
            description["state_low"],
            description["state_high"],
        )
        self.client, self.timeout = client, timeout

    def _model(self, s, u):
        out = self.client.query(messages.encode_model_request(s, u), timeout=self.timeout)
        return messages.decode_model_reply(out)

    def _integrate(self, s, u):
        return self._wrap(np.array(self._model(s, u)[0]))

    def reward(self, states: ArrayLike) -> np.ndarray:
        s = np.asarray(states, dtype=np.float64)
        # R depends on the state only; the action must still be one of A, which the
        # model RPC insists on (the cart-pole's A = {-10, 10} has no 0)
        return np.array(self._model(s, np.full(s.shape[0], self.actions[0]))[1])

    def describe(self) -> dict:
        return dict(self.description)


class RemotePolicy:
    """A policy answered by the transfer node: states (n, d) -> actions (n,)."""

    def __init__(self, client: Any, timeout: float = RPC_TIMEOUT):
        self.client, self.timeout = client, timeout

    def predict(self, states: ArrayLike) -> np.ndarray:
        return self.client.query(np.asarray(states, dtype=np.float64), timeout=self.timeout)[:, 0]
