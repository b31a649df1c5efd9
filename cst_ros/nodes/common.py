"""What the cst_ros nodes share: QoS, topic names, the experiment's parameters, remote models.

The nodes hold no physics of their own except the simulator: every other node sees a
task through ``RemoteSystem``, a core ``System`` whose one-step integration and reward
are answered by the simulator's model RPC.  The core algorithms therefore run
unchanged inside the nodes, and a node pipeline reproduces the core library's numbers
for the same seed and parameters.
"""

import dataclasses
import json
import math
import traceback
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cst_ros.core.config import (
    EvaluationConfig,
    ExperimentConfig,
    FVIConfig,
    MappingConfig,
    Section,
    SourceTaskConfig,
    TargetTaskConfig,
    TransferConfig,
    setting,
)
from cst_ros.core.experiment import Setup
from cst_ros.core.features import FEATURE_SETS
from cst_ros.core.inter_state_mapping import StateSpace
from cst_ros.core.systems import SYSTEMS, System
from cst_ros.ros.arrays import MAX_ABS
from cst_ros.ros.params import declare_section
from cst_ros.ros.throttle import ThrottledLog

# Topic names, relative so that namespaces and remaps apply (see msg_docs/).
TASK_DESCRIPTION = "task_description"  # std_msgs/String, latched, JSON
TRANSITIONS = "transitions"  # std_msgs/Float64MultiArray rows [s, a, s']
MODEL_REQUEST, MODEL_REPLY = "model/request", "model/reply"  # rows [s, a] -> [s', R(s)]
CHI = "chi"  # Float64MultiArray, latched: chi's training set
CHI_REQUEST, CHI_REPLY = "chi/request", "chi/reply"  # s2 -> chi(s2)
PI_TR = "pi_tr"  # Float64MultiArray, latched: pairs [s2, a2]
PI_TR_REQUEST, PI_TR_REPLY = "pi_tr/request", "pi_tr/reply"  # s2 -> pi_tr(s2)
PSI = "psi"  # Float64MultiArray, latched: the fitted Psi
PROGRESS = "progress"  # std_msgs/String, JSON per outer iteration
RESULT = "result"  # std_msgs/String, latched, JSON

RPC_TIMEOUT = 30.0  # s; a batch of 10^5 model steps stays far below it


def latched_qos(depth=1):
    """Reliable + transient local: late subscribers get the last ``depth`` messages."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


def reliable_qos(depth=100):
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


# -- parameters of the experiment (same names as in config/*.yaml) ----------------------
# Their defaults, units, ranges and descriptions are the fields of cst_ros.core.config's
# dataclasses; cst_ros.ros.params declares them (all read-only: a run uses one value
# throughout, so a change would be accepted and silently ignored).
TASK_CONFIGS = {"source": SourceTaskConfig, "target": TargetTaskConfig}
SECTIONS = {
    "mapping": MappingConfig,
    "transfer": TransferConfig,
    "fvi": FVIConfig,
    "evaluation": EvaluationConfig,
}
RUN_FIELDS = ("experiment", "seed", "samples", "gamma")  # ExperimentConfig's own scalars


@dataclass(frozen=True)
class RunLabel(Section):
    """The launch a node belongs to."""

    # copied into every result and diagnostics message, so `cst-ros launch` can tell its own
    # run's results from those of another launch sharing the ROS domain
    run_id: str = setting("", "id of the launch this node belongs to (label only)")


def declare_experiment(
    node: Node,
    sections: tuple[str, ...] = (),
    tasks: dict[str, tuple[str, ...]] | None = None,
    systems: dict[str, dict] | None = None,
) -> tuple[ExperimentConfig, str]:
    """Declare the experiment's parameters a node uses and return them with its run id.

    Parameters
    ----------
    sections : names of ``ExperimentConfig`` sections to declare in full (``"mapping"``,
        ``"transfer"``, ``"fvi"``, ``"evaluation"``); the others keep their defaults.
    tasks : ``{role: field names}`` of the task sections to declare, e.g.
        ``{"target": ("subspace", "features")}``.
    systems : ``{role: system dict}`` where the node hosts the system (the simulator);
        elsewhere a task's ``system`` is None: the node learns it from the task description.
    """
    top = declare_section(node, ExperimentConfig, names=RUN_FIELDS)
    run_id = declare_section(node, RunLabel).run_id
    parts = {name: declare_section(node, SECTIONS[name]) for name in sections}
    for role, names in (tasks or {}).items():
        system = (systems or {}).get(role)
        parts[role] = declare_section(
            node, TASK_CONFIGS[role], names=names, extra={"system": system}
        )
    for role, cls in TASK_CONFIGS.items():
        parts.setdefault(role, cls(system=None))
    return dataclasses.replace(top, **parts), run_id


def introspect(node, service):
    """Publish the service's requests and responses on <service>/_service_event, so a bag
    records service traffic too (rcl service introspection, Jazzy)."""
    from rclpy.service_introspection import ServiceIntrospectionState

    service.configure_introspection(
        node.get_clock(), reliable_qos(100), ServiceIntrospectionState.CONTENTS
    )
    return service


class Diagnostics:
    """One diagnostic status, latched on ``topic`` and also sent on /diagnostics."""

    def __init__(self, node, topic, name):
        from diagnostic_msgs.msg import DiagnosticArray

        self.node, self.name = node, name
        self.latched = node.create_publisher(DiagnosticArray, topic, latched_qos())
        # depth 100 like every volatile topic the recorder must get in full (see joint_states)
        self.aggregate = node.create_publisher(DiagnosticArray, "/diagnostics", reliable_qos(100))

    def publish(self, message, values):
        """An OK status with ``values`` (dict) as key/value strings."""
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        if self.node.has_parameter("run_id"):
            values = {**values, "run_id": self.node.get_parameter("run_id").value}
        status = DiagnosticStatus(
            level=DiagnosticStatus.OK,
            name=self.name,
            message=message,
            hardware_id="cst_ros",
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()],
        )
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.node.get_clock().now().to_msg()
        self.latched.publish(arr)
        self.aggregate.publish(arr)


def trigger_reply(node, what, action, resp):
    """Fill a std_srvs/Trigger response from ``action()`` (a dict, sent as JSON); a failure
    is a reply with the reason and a log line, never a crash of the node."""
    try:
        resp.message = json.dumps(action())
        resp.success = True
    except Exception as exc:  # noqa: BLE001 - any failure becomes the reply's reason
        node.get_logger().warning(f"{what}: {exc}")
        resp.success, resp.message = False, str(exc)
    return resp


def make_setup(
    config: ExperimentConfig,
    source: System | None = None,
    target: System | None = None,
    source_space: StateSpace | None = None,
    target_space: StateSpace | None = None,
) -> Setup:
    """A core ``Setup`` from a node's ``ExperimentConfig`` and remote systems or spaces.

    A task given as a ``RemoteSystem`` takes its subspace and feature set from its task
    description, a task given as a space its subspace (a node that declares them has
    checked that they agree): a node that does not declare them (mapper, transfer) never
    sees a default in their place.
    """
    systems = {"source": source, "target": target}
    spaces = {"source": source_space, "target": target_space}
    tasks = {}
    for role, system in systems.items():
        changes = {}
        if system is not None:
            d = system.describe()
            spaces[role] = system.space(d["subspace"])
            changes["features"] = d["features"]
        if spaces[role] is not None:
            changes["subspace"] = list(spaces[role].subspace)
        tasks[role] = dataclasses.replace(getattr(config, role), **changes)
    return Setup(
        dataclasses.replace(config, **tasks),
        source,
        target,
        spaces["source"],
        spaces["target"],
    )


# -- validation of everything a node receives ------------------------------------------
# A callback validates the whole message before it touches state; what fails is logged
# (throttled per topic) and the node keeps its last good state. Bounds on batches are in
# cst_ros.ros.arrays (MAX_ABS, MAX_ROWS, MAX_COLS); the ones on task descriptions here.
MAX_DESCRIPTION_CHARS = 1 << 20  # a real description is ~1 kB
MAX_STATE_DIM = 16  # the tasks have 2-4; polynomial features grow as d^4
MAX_ACTIONS = 64
MAX_NAME_CHARS = 64
MAX_DT = 3600.0  # s
MAX_SUBSTEPS = 10_000
MAX_FIRST_ROW = 10**8  # the largest n_transitions a simulator accepts
MAX_EARLY_BATCHES = 1000  # batches held while their task description is missing
ROLES = ("source", "target")


def _json(text, what):
    if not isinstance(text, str):
        raise ValueError(f"{what}: expected a JSON string, got {type(text).__name__}")
    if len(text) > MAX_DESCRIPTION_CHARS:
        raise ValueError(f"{what}: {len(text)} characters, at most {MAX_DESCRIPTION_CHARS}")

    def no_constants(name):  # NaN / Infinity are not JSON, but Python's json accepts them
        raise ValueError(f"non-finite number {name}")

    try:
        return json.loads(text, parse_constant=no_constants)
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"{what}: not valid JSON ({str(exc)[:200]})") from None


def _names(d, key, what, *, length=None, allow_empty=False, within=None):
    v = d.get(key)
    if not isinstance(v, list) or not all(isinstance(n, str) for n in v):
        raise ValueError(f"{what}: '{key}' must be a list of strings, got {_short(v)}")
    if not allow_empty and not v:
        raise ValueError(f"{what}: '{key}' must not be empty")
    if len(v) > MAX_STATE_DIM:
        raise ValueError(f"{what}: '{key}' has {len(v)} entries, at most {MAX_STATE_DIM}")
    if length is not None and len(v) != length:
        raise ValueError(f"{what}: '{key}' has {len(v)} entries, expected {length}")
    if any(not n or len(n) > MAX_NAME_CHARS for n in v):
        raise ValueError(f"{what}: '{key}' entries must be 1-{MAX_NAME_CHARS} characters")
    if within is None and len(set(v)) != len(v):
        raise ValueError(f"{what}: '{key}' has duplicate names {v}")
    if within is not None:
        unknown = [n for n in v if n not in within]
        if unknown or len(set(v)) != len(v):
            raise ValueError(
                f"{what}: '{key}' must be distinct names of state_names {list(within)}, got {v}"
            )
    return v


def _number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _numbers(d, key, what, *, length=None, bound=MAX_ABS):
    v = d.get(key)
    if not isinstance(v, list) or not v or not all(_number(x) for x in v):
        raise ValueError(
            f"{what}: '{key}' must be a non-empty list of finite numbers, got {_short(v)}"
        )
    if length is not None and len(v) != length:
        raise ValueError(f"{what}: '{key}' has {len(v)} entries, expected {length}")
    if any(abs(x) > bound for x in v):
        raise ValueError(f"{what}: '{key}' exceeds the magnitude bound {bound:g}")
    return v


def _short(v):
    text = json.dumps(v) if not isinstance(v, str) else repr(v)
    return text if len(text) <= 80 else text[:77] + "..."


def parse_description(text, role=None):
    """The JSON task description published by a simulator, validated field by field.

    Every field a node uses is checked for type, length and consistency (names of
    ``angle_names`` and ``subspace`` among ``state_names``, bounds per state, distinct
    finite actions within ``MAX_ABS``); ``role``, if given, must match. Raises
    ``ValueError`` naming the field.
    """
    what = "task description"
    d = _json(text, what)
    if not isinstance(d, dict):
        raise ValueError(f"{what}: expected a JSON object, got {type(d).__name__}")
    missing = [
        k
        for k in (
            "role",
            "kind",
            "state_names",
            "angle_names",
            "actions",
            "dt",
            "state_low",
            "state_high",
            "subspace",
            "features",
        )
        if k not in d
    ]
    if missing:
        raise ValueError(f"{what}: missing keys {missing}")
    if not isinstance(d["role"], str) or d["role"] not in ROLES:
        raise ValueError(f"{what}: 'role' must be one of {list(ROLES)}, got {_short(d['role'])}")
    if role is not None and d["role"] != role:
        raise ValueError(f"{what}: 'role' is {d['role']!r} on the {role} topic")
    if not isinstance(d["kind"], str) or d["kind"] not in SYSTEMS:
        raise ValueError(f"{what}: 'kind' must be one of {list(SYSTEMS)}, got {_short(d['kind'])}")
    names = _names(d, "state_names", what)
    if "state_units" in d:
        _units(d, what, len(names))
    _names(d, "angle_names", what, allow_empty=True, within=names)
    _names(d, "subspace", what, within=names)
    actions = _numbers(d, "actions", what)
    if len(actions) > MAX_ACTIONS or len(set(actions)) != len(actions):
        raise ValueError(
            f"{what}: 'actions' must be 1-{MAX_ACTIONS} distinct values, got {_short(actions)}"
        )
    if not _number(d["dt"]) or not 0 < d["dt"] <= MAX_DT:
        raise ValueError(
            f"{what}: 'dt' must be a number in (0, {MAX_DT:g}] s, got {_short(d['dt'])}"
        )
    substeps = d.get("substeps", 1)
    if (
        not isinstance(substeps, int)
        or isinstance(substeps, bool)
        or not 1 <= substeps <= MAX_SUBSTEPS
    ):
        raise ValueError(
            f"{what}: 'substeps' must be an integer in [1, {MAX_SUBSTEPS}], got {_short(substeps)}"
        )
    low = _numbers(d, "state_low", what, length=len(names))
    high = _numbers(d, "state_high", what, length=len(names))
    if any(h <= lo for lo, h in zip(low, high)):
        raise ValueError(f"{what}: every 'state_high' entry must exceed 'state_low'")
    if not isinstance(d["features"], str) or d["features"] not in FEATURE_SETS:
        raise ValueError(
            f"{what}: 'features' must be one of {list(FEATURE_SETS)}, got {_short(d['features'])}"
        )
    for key in ("seed", "samples", "transitions"):
        v = d.get(key, 0)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise ValueError(f"{what}: '{key}' must be a non-negative integer, got {_short(v)}")
    return d


def _units(d, what, length):
    v = d["state_units"]
    if not isinstance(v, list) or len(v) != length or not all(isinstance(u, str) for u in v):
        raise ValueError(
            f"{what}: 'state_units' must be a list of {length} strings, got {_short(v)}"
        )


def same_task(a, b):
    """Whether two validated descriptions describe the same task (ignoring key order)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def space_from_json(text, what):
    """A StateSpace from the JSON object ``{"state_names", "angle_names", "subspace"}``."""
    d = _json(text, what)
    if not isinstance(d, dict) or set(d) != {"state_names", "angle_names", "subspace"}:
        raise ValueError(
            f"{what}: expected an object with exactly state_names, angle_names, "
            f"subspace, got {_short(d)}"
        )
    names = _names(d, "state_names", what)
    _names(d, "angle_names", what, allow_empty=True, within=names)
    _names(d, "subspace", what, within=names)
    return StateSpace(d["state_names"], d["angle_names"], d["subspace"])


def space_matches(space, desc):
    """Whether a StateSpace is the one of a task description."""
    return (
        list(space.state_names) == desc["state_names"]
        and list(space.angle_names) == desc["angle_names"]
        and list(space.subspace) == desc["subspace"]
    )


def check_actions(values, actions, what):
    """``values`` (any shape) must all be members of the action set ``actions``."""
    actions = np.asarray(actions, dtype=np.float64)
    ok = np.isclose(np.asarray(values)[..., None], actions, rtol=0.0, atol=1e-9).any(axis=-1)
    if not ok.all():
        bad = np.asarray(values)[~ok]
        raise ValueError(
            f"{what}: {bad.size} action(s) not in the action set "
            f"{actions.tolist()} (first: {bad.ravel()[0]:g})"
        )


def tag_int(tags, key, default, low, high):
    """The integer value of a ``key:value`` tag within [low, high], or ``default``."""
    raw = tag_value(tags, key)
    if raw is None:
        return default
    try:
        v = int(raw)
    except ValueError:
        raise ValueError(f"tag '{key}:{raw[:40]}' is not an integer") from None
    if not low <= v <= high:
        raise ValueError(f"tag '{key}:{v}' out of range [{low}, {high}]")
    return v


def guarded(node, what, callback):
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

    def __init__(self, description, client, timeout=RPC_TIMEOUT):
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
        out = self.client.query(np.concatenate([s, u[:, None]], axis=1), timeout=self.timeout)
        return out[:, :-1], out[:, -1]

    def _integrate(self, s, u):
        return self._wrap(np.array(self._model(s, u)[0]))

    def reward(self, states):
        s = np.asarray(states, dtype=np.float64)
        # R depends on the state only; the action must still be one of A, which the
        # model RPC insists on (the cart-pole's A = {-10, 10} has no 0)
        return np.array(self._model(s, np.full(s.shape[0], self.actions[0]))[1])

    def describe(self):
        return dict(self.description)


class RemotePolicy:
    """A policy answered by the transfer node: states (n, d) -> actions (n,)."""

    def __init__(self, client, timeout=RPC_TIMEOUT):
        self.client, self.timeout = client, timeout

    def predict(self, states):
        return self.client.query(np.asarray(states, dtype=np.float64), timeout=self.timeout)[:, 0]


def tag_value(tags, key, default=None):
    """The value of the first ``key:value`` tag, or ``default``."""
    prefix = key + ":"
    for t in tags:
        if t.startswith(prefix):
            return t[len(prefix) :]
    return default
