"""The cst_ros wire protocol: every topic and service of the graph, and the codec of each message.

This module is the one home of

* the **topic table** (:data:`TOPICS`): for every topic and service the name the nodes
  use (relative or private, so that namespaces and remaps apply), the type, the QoS and
  which executables publish / subscribe (serve / call). The names as launched follow
  from it and :data:`cst_ros.launch.graph.GRAPH` (:func:`launched_names`); ``msg_docs/`` is
  checked against this table by ``test/test_msg_docs.py``;
* the **RPC specs** (:class:`ArrayRpc`): request/reply of float batches, served and
  called through :func:`cst_ros.ros.rpc.serve` / :func:`cst_ros.ros.rpc.client`;
* an **encode/decode pair per message kind** (transitions, task description, chi, pi_tr,
  Psi, progress, result, diagnostics, experiment, model queries). Every decoder is also
  the message's validator: it returns values a node can use as they are or raises
  ``ValueError`` with a message that names the field and what was expected;

The byte layout is that of ``std_msgs/Float64MultiArray`` batches
(:mod:`cst_ros.ros.arrays`) with ``key:value`` tags, and JSON in ``std_msgs/String``.

Import cost: the ROS 2 launch file imports :mod:`cst_ros.launch`, and through it this
module, in ros2cli's own Python (numpy and the message packages, no scipy), so the core
classes that need scipy are imported inside the decoders that build them.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, String

from cst_ros.core._validation import MAX_ABS, shown
from cst_ros.core.features import FEATURE_SETS, is_feature_set
from cst_ros.core.state_space import StateSpace
from cst_ros.core.task_description import (
    MAX_TRANSITIONS,
    WHAT,
    TaskDescription,
    check_space,
)
from cst_ros.ros.arrays import (
    MAX_ABS_PSI,
    MAX_COLS,
    MAX_ROWS,
    batch_to_msg,
    msg_tags,
    msg_to_batch,
)

# -- QoS ----------------------------------------------------------------------------------
# RPC topics keep all: a reliable reader that is not the peer (the bag recorder) must get
# every request and reply (measured: keep-last 64 lost 20-26 messages to the recorder in 2
# of 4 launches).
RPC_DEPTH = 0


def _reliable(depth: int, durability: DurabilityPolicy, keep_all: bool = False) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=durability,
    )


def latched_qos(depth: int = 1) -> QoSProfile:
    """Reliable + transient local: late subscribers get the last ``depth`` messages."""
    return _reliable(depth, DurabilityPolicy.TRANSIENT_LOCAL)


def reliable_qos(depth: int = 100) -> QoSProfile:
    """Reliable + volatile, keep last ``depth``."""
    return _reliable(depth, DurabilityPolicy.VOLATILE)


def rpc_qos(depth: int = RPC_DEPTH) -> QoSProfile:
    """QoS of both RPC topics: reliable, volatile, keep last ``depth`` (0: keep all)."""
    if depth == 0:
        return _reliable(1, DurabilityPolicy.VOLATILE, keep_all=True)
    return reliable_qos(depth)


_QOS = {"latched": latched_qos, "reliable": reliable_qos, "rpc": rpc_qos}


def _import_type(name: str) -> type:
    pkg, kind, cls = name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), cls)


# -- the topic table ------------------------------------------------------------------------
@dataclass(frozen=True)
class Topic:
    """One topic of the graph.

    Parameters
    ----------
    name : str
        As the node creates it: relative (``task_description``), private (``~/psi``) or
        absolute (``/diagnostics``).
    type : str
        ``pkg/msg/Type``.
    qos : str
        ``latched(d)``, ``reliable(d)`` or ``rpc``, as in msg_docs/README.md;
        ``latched(depth)`` where the publisher sizes its history at run time.
    publishers, subscribers : tuple of str
        Executables (``simulator_node``, ...) or ``launch`` (the ``cst-ros launch``
        monitor) that publish / subscribe.
    page : str
        The msg_docs page (``topic_chi.md``), or ``README.md#...``.
    subscriber_qos : str, optional
        Where the subscription's QoS differs from the publisher's.
    named_by_subscribers : bool
        The subscribers' name resolution gives the names as launched (an RPC request,
        whose server fixes the name and whose clients only use it).
    """

    name: str
    type: str
    qos: str
    publishers: tuple[str, ...]
    subscribers: tuple[str, ...] = ()
    page: str = ""
    subscriber_qos: str | None = None
    named_by_subscribers: bool = False

    is_service = False

    @property
    def msg_type(self) -> type:
        """The Python message class, imported on first use."""
        return _import_type(self.type)

    def profile(self, depth: int | None = None, *, subscriber: bool = False) -> QoSProfile:
        """The rclpy QoS; ``depth`` for the run-time sized ``latched(depth)``."""
        spec = self.subscriber_qos if subscriber and self.subscriber_qos else self.qos
        kind, _, arg = spec.partition("(")
        if kind not in _QOS:
            raise ValueError(f"{self.name}: no QoS profile for {spec!r}")
        arg = arg.rstrip(")")
        if arg == "depth":
            if depth is None:
                raise ValueError(f"{self.name}: the publisher's depth must be given")
            return _QOS[kind](depth)
        return _QOS[kind](int(arg)) if arg else _QOS[kind]()


@dataclass(frozen=True)
class TriggerService:
    """A ``std_srvs/srv/Trigger`` service of the graph (:meth:`cst_ros.ros.node.CstNode.trigger`).

    ``name`` as the server creates it (``~/run``); ``servers`` / ``clients``: executables or
    ``launch``; ``page``: its msg_docs page.  In the table beside the topics, so
    ``publishers`` / ``subscribers`` are its servers / clients.
    """

    name: str
    servers: tuple[str, ...]
    clients: tuple[str, ...] = ()
    page: str = ""

    type = "std_srvs/srv/Trigger"
    qos = "service"
    is_service = True
    named_by_subscribers = False
    subscriber_qos = None

    @property
    def publishers(self) -> tuple[str, ...]:
        return self.servers

    @property
    def subscribers(self) -> tuple[str, ...]:
        return self.clients

    @property
    def msg_type(self) -> type:
        """The Python service class, imported on first use."""
        return _import_type(self.type)


@dataclass(frozen=True)
class ArrayRpc:
    """A request/reply of float batches: the graph's RPCs (:mod:`cst_ros.ros.rpc`), no ROS
    service but a pair of topics.

    It travels as two ``Float64MultiArray`` topics ``<name>/request`` and
    ``<name>/reply`` (QoS ``rpc``). With a full ROS install a ``.srv`` with the same
    request and response could replace it: nodes only use :func:`cst_ros.ros.rpc.serve`
    and :func:`cst_ros.ros.rpc.client` with this spec.

    Parameters
    ----------
    name : str
        Relative base name (``model``, ``chi``, ``pi_tr``).
    request, reply : str
        The row layouts (documentation, also in the request/reply pages).
    servers, clients : tuple of str
        Executables.
    pages : (str, str)
        The msg_docs pages of the request and the reply topic.
    """

    name: str
    request: str
    reply: str
    servers: tuple[str, ...]
    clients: tuple[str, ...] = ()
    pages: tuple[str, str] = ("", "")

    def topics(self, prefix: str | None = None) -> tuple[str, str]:
        """(request topic, reply topic), under ``prefix`` instead of ``name`` if given."""
        base = self.name if prefix is None else prefix
        return f"{base}/request", f"{base}/reply"

    def as_topics(self) -> tuple[Topic, Topic]:
        """The two table entries of the pair."""
        req, rep = self.topics()
        f64 = "std_msgs/msg/Float64MultiArray"
        return (
            Topic(req, f64, "rpc", self.clients, self.servers, self.pages[0], None, True),
            Topic(rep, f64, "rpc", self.servers, self.clients, self.pages[1]),
        )


# who publishes / subscribes: the node executables, and `cst-ros launch`'s monitor
SIM, MAPPER, TRANSFER, FVI, CONTROLLER, LAUNCH = (
    "simulator_node",
    "mapper_node",
    "transfer_node",
    "fvi_node",
    "controller_node",
    "launch",
)
F64, STRING = "std_msgs/msg/Float64MultiArray", "std_msgs/msg/String"
DIAG = "diagnostic_msgs/msg/DiagnosticArray"

TASK_DESCRIPTION = Topic(
    "task_description", STRING, "latched(1)", (SIM,), (MAPPER, TRANSFER, FVI),
    "topic_task_description.md",
)  # fmt: skip
TRANSITIONS = Topic(
    "transitions", F64, "latched(depth)", (SIM,), (MAPPER, FVI), "topic_transitions.md",
    subscriber_qos="latched(1000)",
)  # fmt: skip
JOINT_STATES = Topic(
    "joint_states", "sensor_msgs/msg/JointState", "reliable(100)", (SIM,), (CONTROLLER,),
    "topic_joint_states.md",
)  # fmt: skip
# named by the simulators that take them (a controller drives one of them)
COMMANDS = Topic(
    "commands", F64, "reliable(10)", (CONTROLLER,), (SIM,), "topic_commands.md",
    named_by_subscribers=True,
)  # fmt: skip
CHI = Topic("chi", F64, "latched(1)", (MAPPER,), (TRANSFER,), "topic_chi.md")
CHI_DIAGNOSTICS = Topic(
    "chi/diagnostics", DIAG, "latched(1)", (MAPPER,), (LAUNCH,), "topic_chi_diagnostics.md"
)
PI_TR = Topic("pi_tr", F64, "latched(1)", (TRANSFER,), (FVI, CONTROLLER), "topic_pi_tr.md")
PI_TR_DIAGNOSTICS = Topic(
    "pi_tr/diagnostics", DIAG, "latched(1)", (TRANSFER,), (LAUNCH,), "topic_pi_tr_diagnostics.md"
)
DIAGNOSTICS = Topic(
    "/diagnostics", DIAG, "reliable(100)", (MAPPER, TRANSFER, CONTROLLER), (),
    "topic_diagnostics.md",
)  # fmt: skip
PSI = Topic("~/psi", F64, "latched(1)", (FVI,), (TRANSFER, CONTROLLER), "topic_fvi_psi.md")
PROGRESS = Topic("~/progress", STRING, "latched(100)", (FVI,), (LAUNCH,), "topic_fvi_progress.md")
RESULT = Topic(
    "~/result", STRING, "latched(1)", (FVI,), (LAUNCH, CONTROLLER), "topic_fvi_result.md"
)
CONTROLLER_DIAGNOSTICS = Topic(
    "~/diagnostics", DIAG, "latched(1)", (CONTROLLER,), (), "topic_controller_diagnostics.md"
)
DRIVE = Topic(
    "~/drive", STRING, "latched(1)", (CONTROLLER,), (LAUNCH,), "topic_controller_drive.md"
)
EXPERIMENT = Topic(
    "/cst_ros/experiment", STRING, "latched(1)", (LAUNCH,), (), "topic_experiment.md"
)
# each `cst-ros launch` of a run (the lead and those that --join it from other hosts)
LAUNCH_STATUS = Topic(
    "/cst_ros/launch_status", STRING, "latched(1)", (LAUNCH,), (LAUNCH,),
    "topic_launch_status.md",
)  # fmt: skip
# every cst_ros process reports its counts (cst_ros.ros.sent)
SENT = Topic(
    "/cst_ros/sent", DIAG, "latched(100)", (SIM, MAPPER, TRANSFER, FVI, CONTROLLER, LAUNCH),
    (LAUNCH,), "README.md#sent-counts",
)  # fmt: skip

MODEL = ArrayRpc(
    "model",
    "rows [s (d), a (1)], a in the action set",
    "rows [s' (d), R(s) (1)]",
    (SIM,),
    (FVI, TRANSFER),
    ("topic_model_request.md", "topic_model_reply.md"),
)
ROLLOUT = ArrayRpc(
    "rollout",
    "start states (n, d); tag 'rollout:' + JSON {steps, features, psi, gamma, reply}",
    "reply states: rows [s_t (d), a_t, taken] for t = 0..steps; rewards: (steps + 2, n)",
    (SIM,),
    (FVI,),
    ("topic_rollout_request.md", "topic_rollout_reply.md"),
)
CHI_RPC = ArrayRpc(
    "chi",
    "target states (n, d2)",
    "chi(s2) (n, d1)",
    (MAPPER,),
    (),
    ("topic_chi_request.md", "topic_chi_reply.md"),
)
PI_TR_RPC = ArrayRpc(
    "pi_tr",
    "target states (n, d2)",
    "actions (n, 1) in A2",
    (TRANSFER,),
    (FVI,),
    ("topic_pi_tr_request.md", "topic_pi_tr_reply.md"),
)
SERVICES = (MODEL, ROLLOUT, CHI_RPC, PI_TR_RPC)

RESET = TriggerService("~/reset", (SIM,), (CONTROLLER,), "srv_simulator_reset.md")
PUBLISH_TRANSITIONS = TriggerService(
    "~/publish_transitions", (SIM,), (LAUNCH,), "srv_simulator_publish_transitions.md"
)
LEARN = TriggerService("~/learn", (MAPPER,), (), "srv_mapper_learn.md")
REBUILD = TriggerService("~/rebuild", (TRANSFER,), (), "srv_transfer_rebuild.md")
RUN = TriggerService("~/run", (FVI,), (LAUNCH,), "srv_fvi_run.md")
TRIGGERS = (RESET, PUBLISH_TRANSITIONS, LEARN, REBUILD, RUN)
# every Trigger service publishes its events on <service>/_service_event (rcl service
# introspection, cst_ros.ros.node.CstNode.trigger); not in TOPICS: one per service
SERVICE_EVENT = Topic(
    "<service>/_service_event", "std_srvs/srv/Trigger_Event", "reliable(100)",
    tuple(sorted({s for t in TRIGGERS for s in t.publishers})), (),
    "README.md#service-introspection",
)  # fmt: skip

TOPICS: tuple[Topic | TriggerService, ...] = (
    TASK_DESCRIPTION,
    TRANSITIONS,
    *MODEL.as_topics(),
    *ROLLOUT.as_topics(),
    JOINT_STATES,
    COMMANDS,
    CHI,
    *CHI_RPC.as_topics(),
    CHI_DIAGNOSTICS,
    PI_TR,
    *PI_TR_RPC.as_topics(),
    PI_TR_DIAGNOSTICS,
    DIAGNOSTICS,
    PSI,
    PROGRESS,
    RESULT,
    CONTROLLER_DIAGNOSTICS,
    DRIVE,
    EXPERIMENT,
    LAUNCH_STATUS,
    SENT,
    *TRIGGERS,
)


def resolve(name: str, namespace: str, node: str) -> str:
    """The fully qualified name of ``name`` for a node ``node`` in ``namespace`` (rcl's rule)."""
    ns = namespace.rstrip("/")
    if name.startswith("/"):
        return name
    if name.startswith("~/"):
        return f"{ns}/{node}/{name[2:]}"
    return f"{ns}/{name}"


def launched_names(topic: Topic, graph: Iterable[Sequence]) -> list[str]:
    """Names of ``topic`` in a launched graph (rows ``(process, module, namespace, node,
    params)`` as :data:`cst_ros.launch.graph.GRAPH`), resolved for every publisher (server), or
    for every subscriber if no node of the graph publishes it (or ``named_by_subscribers``)."""
    graph = list(graph)
    sides = (topic.publishers, topic.subscribers)
    for side in reversed(sides) if topic.named_by_subscribers else sides:
        names = [
            resolve(topic.name, ns, node) for _, module, ns, node, _ in graph if module in side
        ]
        if names:
            return list(dict.fromkeys(names))
    return [topic.name] if topic.name.startswith("/") else []


# -- tags -------------------------------------------------------------------------------------
def tag_value(tags: Iterable[str], key: str, default: str | None = None) -> str | None:
    """The value of the first ``key:value`` tag, or ``default``."""
    prefix = key + ":"
    for t in tags:
        if t.startswith(prefix):
            return t[len(prefix) :]
    return default


def tag_int(tags: Iterable[str], key: str, default: Any, low: int, high: int) -> Any:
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


# -- limits on what a node accepts (msg_docs/README.md, "Limits") --------------------------
# Bounds on batches are in cst_ros.ros.arrays (MAX_ROWS, MAX_COLS) and core/_validation (MAX_ABS).
# Those of the task description are in cst_ros.core.task_description.
MAX_DESCRIPTION_CHARS = 1 << 20  # a real description is ~1 kB
MAX_FIRST_ROW = MAX_TRANSITIONS


# -- transitions --------------------------------------------------------------------------
# Their order is cst_ros.nodes.common.TransitionBuffer's (first_row tags, then arrival).
def encode_transitions(rows: np.ndarray, first_row: int, total: int) -> Float64MultiArray:
    """A batch of transitions, rows ``[s (d), a (1), s' (d)]``, tagged with its position."""
    return batch_to_msg(rows, tags=[f"first_row:{first_row}", f"total:{total}"])


def decode_transitions(
    msg: Float64MultiArray, description: Mapping | None = None, *, validate: bool = True
) -> tuple[np.ndarray, int | None]:
    """(rows, first_row or None) of a transitions batch, validated.

    Rows are finite within ``MAX_ABS``; with the task's ``description`` they must have
    ``2 d + 1`` columns and actions in the action set. ``validate=False`` checks only the
    layout (a bag read offline: the rows as recorded).
    """
    if not validate:
        rows = msg_to_batch(msg, check_finite=False, allow_empty=True)
    elif description is None:
        rows = msg_to_batch(msg, max_abs=MAX_ABS)
    else:
        d = len(description["state_names"])
        rows = msg_to_batch(msg, dim=2 * d + 1, max_abs=MAX_ABS)
        check_actions(rows[:, d], description["actions"], "column a")
    return rows, tag_int(msg_tags(msg), "first_row", None, 0, MAX_FIRST_ROW)


def check_actions(values: Any, actions: Sequence[float], what: str) -> None:
    """``values`` (any shape) must all be members of the action set ``actions``."""
    actions = np.asarray(actions, dtype=np.float64)
    ok = np.isclose(np.asarray(values)[..., None], actions, rtol=0.0, atol=1e-9).any(axis=-1)
    if not ok.all():
        bad = np.asarray(values)[~ok]
        raise ValueError(
            f"{what}: {bad.size} action(s) not in the action set "
            f"{actions.tolist()} (first: {bad.ravel()[0]:g})"
        )


def decode_command(msg: Float64MultiArray, actions: Sequence[float]) -> float:
    """The force of a ``commands`` message, ``data = [force]`` with force in ``actions``.

    As ros2_control's forward controllers, only ``data`` is read; the layout is not checked.
    """
    if len(msg.data) != 1 or not np.isfinite(msg.data[0]):
        raise ValueError(
            f"expected data = [force] with 1 finite value, got "
            f"{list(msg.data)[:4]}; command ignored"
        )
    check_actions(np.array(msg.data), actions, "commands (ignored)")
    return float(msg.data[0])


# -- JSON in std_msgs/String and in tags ---------------------------------------------------
def _json(text: Any, what: str) -> Any:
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


def encode_json(obj: Mapping) -> String:
    """A JSON object as ``std_msgs/String`` (progress, result)."""
    return String(data=json.dumps(obj))


def decode_json_object(msg: String | str, what: str) -> dict:
    """The JSON object of a ``std_msgs/String`` (or its text); ``ValueError`` otherwise.

    As ``json.loads``: NaN and Infinity are accepted, since ``json.dumps`` writes them
    (a result may hold a NaN reward); the task description is stricter
    (:func:`parse_description`).
    """
    text = msg if isinstance(msg, str) else msg.data
    try:
        d = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"{what}: not valid JSON ({str(exc)[:200]})") from None
    if not isinstance(d, dict):
        raise ValueError(f"{what}: expected a JSON object, got {type(d).__name__}")
    return d


# -- task description -------------------------------------------------------------------------
def encode_task_description(description: Mapping) -> String:
    """The simulator's task description (``System.describe()`` plus role, subspace, ...)."""
    return String(data=json.dumps(dict(description)))


def parse_description(
    text: str | String, role: str | None = None, allow: Sequence[str] = ()
) -> TaskDescription:
    """The JSON task description published by a simulator, validated field by field
    (:class:`cst_ros.core.task_description.TaskDescription`); ``role``, if given, must
    match. ``kind`` must be one a node may build without importing what the message
    names: a built-in, a gymnasium kind of the table, an installed entry point, or a
    ``package.module:Class`` in ``allow`` (the node's own ``<role>.system.kind``
    parameters).  Raises ``ValueError`` naming the field.
    """
    d = _json(text if isinstance(text, str) else text.data, WHAT)
    return TaskDescription.from_dict(d, role, allow)


def same_task(a: Mapping, b: Mapping) -> bool:
    """Whether two validated descriptions describe the same task (ignoring key order)."""
    return json.dumps(dict(a), sort_keys=True) == json.dumps(dict(b), sort_keys=True)


def space_dict(space: Any) -> dict:
    """A StateSpace (or a task description) as ``{state_names, angle_names, subspace}``."""
    get = space.get if isinstance(space, Mapping) else lambda k: getattr(space, k)
    return {k: list(get(k)) for k in ("state_names", "angle_names", "subspace")}


def space_from_json(text: str, what: str) -> Any:
    """A StateSpace from the JSON object ``{"state_names", "angle_names", "subspace"}``."""
    d = _json(text, what)
    if not isinstance(d, dict) or set(d) != {"state_names", "angle_names", "subspace"}:
        raise ValueError(
            f"{what}: expected an object with exactly state_names, angle_names, "
            f"subspace, got {shown(d)}"
        )
    return StateSpace(*check_space(what, d))


def space_matches(space: Any, desc: Mapping) -> bool:
    """Whether a StateSpace is the one of a task description."""
    return space_dict(space) == space_dict(desc)


# -- chi -----------------------------------------------------------------------------------------
_CHI_TAGS = ("x_dim", "y_dim", "lwr", "source_space", "target_space")


def encode_chi(chi: Any, source: Any, target: Any) -> Float64MultiArray:
    """chi as a latched message: its training set ``[X, Y]`` plus what rebuilds it.

    ``source`` and ``target`` are the task descriptions (or StateSpaces) of both tasks.
    """
    X, Y = chi.training_set()
    lwr = {"n_neighbors": chi.n_neighbors, "bandwidth": chi.bandwidth, "ridge": chi.ridge}
    tags = [
        f"x_dim:{X.shape[1]}",
        f"y_dim:{Y.shape[1]}",
        "lwr:" + json.dumps(lwr),
        "source_space:" + json.dumps(space_dict(source)),
        "target_space:" + json.dumps(space_dict(target)),
    ]
    return batch_to_msg(np.concatenate([X, Y], axis=1), tags=tags)


def _positive(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < float("inf")


def _lwr_settings(text: str) -> dict:
    try:
        d = json.loads(text)
    except (ValueError, RecursionError):
        raise ValueError("chi message: tag lwr is not JSON") from None
    if not isinstance(d, dict) or set(d) != {"n_neighbors", "bandwidth", "ridge"}:
        raise ValueError(
            "chi message: tag lwr must be a JSON object with n_neighbors, bandwidth, ridge"
        )
    k, h, r = d["n_neighbors"], d["bandwidth"], d["ridge"]
    if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= 10_000:
        raise ValueError(
            f"chi message: lwr n_neighbors must be an integer in [1, 10000], got {k!r}"
        )
    for name, v, ok in (
        ("bandwidth", h, h is None or _positive(h)),
        ("ridge", r, _positive(r) or r == 0),
    ):
        if not ok:
            raise ValueError(f"chi message: lwr {name} must be a finite number > 0, got {v!r}")
    return d


def chi_rows(msg: Float64MultiArray) -> np.ndarray:
    """chi's training set ``[X, Y]`` as recorded (layout checked, values as they are)."""
    return msg_to_batch(msg, check_finite=False, allow_empty=True)


def decode_chi(msg: Float64MultiArray, beta1: float) -> Any:
    """Rebuild chi (an InterStateMapping, ``beta1`` from the receiver's parameters) from
    the mapper's latched message, validated: every tag, both spaces, the split, the data."""
    from cst_ros.core.inter_state_mapping import InterStateMapping

    tags = msg_tags(msg)
    spaces = [tag_value(tags, k) for k in ("source_space", "target_space")]
    lwr = tag_value(tags, "lwr")
    if None in spaces or lwr is None:
        raise ValueError(f"chi message: expected tags {', '.join(_CHI_TAGS)}")
    src, tgt = (
        space_from_json(s, f"chi message: tag {k}")
        for s, k in zip(spaces, ("source_space", "target_space"))
    )
    lwr = _lwr_settings(lwr)
    # the embedding (angles as cos, sin) fixes both widths; the tags must agree
    x_want, y_want = (sp.dim + len(sp.angle_names) for sp in (tgt, src))
    x_dim = tag_int(tags, "x_dim", None, 1, MAX_COLS)
    y_dim = tag_int(tags, "y_dim", y_want, 1, MAX_COLS)
    if (x_dim, y_dim) != (x_want, y_want):
        raise ValueError(
            f"chi message: x_dim/y_dim {x_dim}/{y_dim} do not match the spaces' "
            f"embedded widths {x_want}/{y_want}"
        )
    rows = msg_to_batch(msg, dim=x_dim + y_dim, max_abs=MAX_ABS)
    chi = InterStateMapping(
        src,
        tgt,
        beta1=beta1,
        n_neighbors=lwr["n_neighbors"],
        bandwidth=lwr["bandwidth"],
        ridge=lwr["ridge"],
    )
    return chi.set_training_set(rows[:, :x_dim], rows[:, x_dim:])


# -- pi_tr ---------------------------------------------------------------------------------------
def encode_pi_tr(pi_tr: Any) -> Float64MultiArray:
    """pi_tr's accepted pairs, rows ``[s2 (d2), a2 (1)]``, tagged with A2 and the share kept."""
    rows = np.concatenate([pi_tr.states_, pi_tr.actions_[:, None]], axis=1)
    return batch_to_msg(
        rows,
        tags=[
            "action_set:" + json.dumps(pi_tr.action_set_.tolist()),
            f"accepted_fraction:{pi_tr.accepted_fraction_:.6f}",
        ],
    )


def decode_pi_tr(
    msg: Float64MultiArray, description: Mapping | None = None, *, validate: bool = True
) -> np.ndarray:
    """pi_tr's pairs, validated: finite within ``MAX_ABS`` and, with the target task's
    ``description``, ``d2 + 1`` columns with actions in A2. ``validate=False``: the rows
    as recorded (layout only)."""
    if not validate:
        return msg_to_batch(msg, check_finite=False, allow_empty=True)
    rows = msg_to_batch(msg, max_abs=MAX_ABS)
    if description is None:
        return rows
    d = len(description["state_names"])
    if rows.shape[1] != d + 1:
        raise ValueError(
            f"expected rows [s2 ({d}), a2 (1)] = {d + 1} columns, got {rows.shape[1]}"
        )
    check_actions(rows[:, d], description["actions"], "column a2")
    return rows


# -- Psi -----------------------------------------------------------------------------------------
def encode_psi(psi: np.ndarray, features: str, mode: str) -> Float64MultiArray:
    """Psi (p weights) as a 1 x p batch, tagged ``features:<kind>`` and ``mode:<mode>``."""
    return batch_to_msg(np.asarray(psi)[None, :], tags=[f"features:{features}", f"mode:{mode}"])


def decode_psi(msg: Float64MultiArray, *, validate: bool = True) -> tuple[str | None, np.ndarray]:
    """(features, weights (p,)) of a Psi message; ``validate=False`` reads a bag as recorded."""
    features = tag_value(msg_tags(msg), "features")
    if not validate:
        return features, msg_to_batch(msg, check_finite=False, allow_empty=True)[0].copy()
    if not is_feature_set(features):
        raise ValueError(
            f"expected a 'features:<kind>' tag with kind in {list(FEATURE_SETS)} or a grid "
            f"name hat<k> / rbf<k>"
        )
    return features, msg_to_batch(msg, rows=1, max_abs=MAX_ABS_PSI)[0].copy()


# -- diagnostics ----------------------------------------------------------------------------
def encode_diagnostics(
    name: str,
    message: str,
    values: Mapping,
    stamp: Any = None,
    hardware_id: str = "cst_ros",
    error: bool = False,
) -> Any:
    """A ``DiagnosticArray`` with one OK (``error``: ERROR) status, ``values`` as
    key/value strings (lists and dicts as JSON)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus(
        level=DiagnosticStatus.ERROR if error else DiagnosticStatus.OK,
        name=name,
        message=message,
        hardware_id=hardware_id,
        values=[KeyValue(key=k, value=_diagnostic_value(v)) for k, v in values.items()],
    )
    arr = DiagnosticArray(status=[status])
    if stamp is not None:
        arr.header.stamp = stamp
    return arr


def _diagnostic_value(v: Any) -> str:
    # lists and dicts (chi's subspaces, the subspace search's ranking) as JSON, which a
    # reader can parse; scalars as str() as before
    return json.dumps(v) if isinstance(v, (list, tuple, dict)) else str(v)


def decode_diagnostics(msg: Any) -> dict[str, str] | None:
    """The key/value strings of the first status, or None for an empty array."""
    return {kv.key: kv.value for kv in msg.status[0].values} if msg.status else None


def diagnostics_error(msg: Any) -> str | None:
    """The message of the first status if it is an ERROR (a stage that failed), or None."""
    from diagnostic_msgs.msg import DiagnosticStatus

    if msg.status and msg.status[0].level == DiagnosticStatus.ERROR:
        return msg.status[0].message
    return None


# -- experiment (published by `cst-ros launch`, read from bags) -------------------------------
def encode_experiment(
    params_file: str, parameters: Mapping, run_id: str = "", reporters: Iterable[str] = ()
) -> str:
    """The JSON of ``/cst_ros/experiment``: the run's flat parameters, its id and the
    processes whose ``/cst_ros/sent`` counts the bag must hold."""
    return json.dumps(
        {
            "params_file": params_file,
            "run_id": run_id,
            "reporters": list(reporters),
            "parameters": dict(parameters),
        }
    )


def decode_experiment(msg: String | str) -> dict:
    """The experiment message, with ``parameters`` checked to be an object."""
    d = decode_json_object(msg, EXPERIMENT.name)
    if not isinstance(d.get("parameters"), dict):
        raise ValueError(f"{EXPERIMENT.name}: 'parameters' must be a JSON object")
    return d


LAUNCH_STATES = ("running", "done", "failed")


def encode_launch_status(
    run_id: str, launch: str, role: str, state: str, reason: str = "", nodes: Iterable[str] = ()
) -> String:
    """``/cst_ros/launch_status``: one launch's part of the run (``role`` lead or join)."""
    if state not in LAUNCH_STATES:
        raise ValueError(f"launch status: state must be one of {LAUNCH_STATES}, got {state!r}")
    return encode_json(
        {
            "run_id": run_id,
            "launch": launch,
            "role": role,
            "state": state,
            "reason": reason,
            "nodes": list(nodes),
        }
    )


def decode_launch_status(msg: String | str) -> dict:
    """The launch status message, its fields checked."""
    d = decode_json_object(msg, LAUNCH_STATUS.name)
    if d.get("state") not in LAUNCH_STATES or d.get("role") not in ("lead", "join"):
        raise ValueError(
            f"{LAUNCH_STATUS.name}: 'state' must be one of {LAUNCH_STATES} and 'role' lead "
            f"or join, got {d.get('state')!r}, {d.get('role')!r}"
        )
    for key in ("run_id", "launch", "reason"):
        if not isinstance(d.get(key), str):
            raise ValueError(f"{LAUNCH_STATUS.name}: {key!r} must be a string")
    return d


# -- model queries (ArrayRpc MODEL) -------------------------------------------------------------
def encode_model_request(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The request rows ``[s, a]`` of a model query."""
    return np.concatenate([states, np.asarray(actions, dtype=np.float64)[:, None]], axis=1)


def decode_model_request(batch: np.ndarray, description: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """(states, actions) of a model request for the task ``description``, validated."""
    d = len(description["state_names"])
    if batch.shape[1] != d + 1:
        raise ValueError(
            f"model query: expected rows [s ({d}), a (1)] = {d + 1} columns, got {batch.shape[1]}"
        )
    check_actions(batch[:, d], description["actions"], "model query: column a")
    return batch[:, :d], batch[:, d]


def encode_model_reply(successors: np.ndarray, rewards: np.ndarray) -> np.ndarray:
    """The reply rows ``[s', R(s)]``."""
    return np.concatenate([successors, np.asarray(rewards)[:, None]], axis=1)


def decode_model_reply(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(successors, rewards) of a model reply."""
    return rows[:, :-1], rows[:, -1]


# -- greedy roll-outs on the simulator (ArrayRpc ROLLOUT) ---------------------------------------
ROLLOUT_TAG = "rollout:"
MAX_ROLLOUT_STEPS = 100_000
ROLLOUT_REPLIES = ("states", "rewards", "samples")


def encode_rollout_request(
    starts: np.ndarray,
    steps: int,
    features: str,
    psi: np.ndarray,
    gamma: float | None,
    rewards: bool = False,
    successors: bool = False,
) -> tuple[np.ndarray, tuple[str, ...]]:
    """(rows, tags) of a roll-out of the greedy policy of ``psi`` on ``features`` (and
    ``gamma`` on a task with a transition reward or terminal states) from ``starts``;
    ``rewards``: the reply is the per-step rewards and the first actions, not the states;
    ``successors``: the states, actions and every visited state's successors (Algorithm
    4's re-sampling, ``policies.greedy_rollout_successors``).  JSON's float text is the
    shortest that reads back to the same float: Psi arrives bit for bit."""
    head = {
        "steps": int(steps),
        "features": features,
        "psi": [float(x) for x in np.asarray(psi, dtype=np.float64)],
        "gamma": None if gamma is None else float(gamma),
        "reply": "rewards" if rewards else "samples" if successors else "states",
    }
    return np.asarray(starts, dtype=np.float64), (ROLLOUT_TAG + json.dumps(head),)


def decode_rollout_request(
    batch: np.ndarray, tags: Sequence[str], state_dim: int
) -> tuple[np.ndarray, int, str, np.ndarray, float | None, str]:
    """(starts, steps, features, psi, gamma, reply) of a roll-out request, validated
    (the length of psi is checked against the feature set by the caller, who builds it);
    ``reply`` is one of ``ROLLOUT_REPLIES``."""
    if batch.shape[1] != state_dim:
        raise ValueError(
            f"rollout: expected start states of {state_dim} columns, got {batch.shape[1]}"
        )
    heads = [t[len(ROLLOUT_TAG) :] for t in tags if t.startswith(ROLLOUT_TAG)]
    if len(heads) != 1:
        raise ValueError(f"rollout: expected one '{ROLLOUT_TAG}<json>' tag, got {len(heads)}")
    try:
        head = json.loads(heads[0])
    except ValueError as exc:
        raise ValueError(f"rollout: the '{ROLLOUT_TAG}' tag is not JSON: {exc}") from None
    if not isinstance(head, dict) or set(head) != {"steps", "features", "psi", "gamma", "reply"}:
        raise ValueError(
            "rollout: the tag must be an object with steps, features, psi, gamma, reply"
        )
    if head["reply"] not in ROLLOUT_REPLIES:
        raise ValueError(
            f"rollout: reply must be 'states', 'rewards' or 'samples', got {head['reply']!r}"
        )
    steps = head["steps"]
    if (
        isinstance(steps, bool)
        or not isinstance(steps, int)
        or not 1 <= steps <= MAX_ROLLOUT_STEPS
    ):
        raise ValueError(f"rollout: steps must be an integer in [1, {MAX_ROLLOUT_STEPS}]")
    if (steps + 1) * batch.shape[0] > MAX_ROWS:
        raise ValueError(
            f"rollout: (steps + 1) x starts = {(steps + 1) * batch.shape[0]} reply rows exceed "
            f"{MAX_ROWS}; split the starts"
        )
    features = head["features"]
    if not isinstance(features, str) or not is_feature_set(features):
        raise ValueError(f"rollout: unknown feature set {features!r}")
    psi = head["psi"]
    if (
        not isinstance(psi, list)
        or not psi
        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in psi)
    ):
        raise ValueError("rollout: psi must be a non-empty list of numbers")
    psi = np.asarray(psi, dtype=np.float64)
    if not np.all(np.isfinite(psi)) or np.max(np.abs(psi)) > MAX_ABS_PSI:
        raise ValueError(f"rollout: psi must be finite with |psi| <= {MAX_ABS_PSI:g}")
    gamma = head["gamma"]
    if gamma is not None and (
        isinstance(gamma, bool) or not isinstance(gamma, (int, float)) or not 0 <= gamma < 1
    ):
        raise ValueError("rollout: gamma must be null or a number in [0, 1)")
    if head["reply"] == "rewards" and batch.shape[0] > MAX_COLS:
        raise ValueError(f"rollout: a rewards reply has one column per start, at most {MAX_COLS}")
    gamma = None if gamma is None else float(gamma)
    return batch, steps, features, psi, gamma, head["reply"]


def encode_rollout_reply(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Rows [s_t, a_t, taken] of a roll-out's states (H + 1, n, d) and actions (H, n)
    (``policies.rollout``; NaN: the start had ended): a_t = 0 and taken = 0 where no action
    was taken, and for t = H."""
    H, n = actions.shape
    a = np.zeros((H + 1, n))
    a[:H] = actions
    taken = np.zeros((H + 1, n))
    taken[:H] = ~np.isnan(actions)
    a[taken == 0] = 0.0
    return np.concatenate([states, a[:, :, None], taken[:, :, None]], axis=2).reshape(
        (H + 1) * n, -1
    )


def decode_rollout_reply(rows: np.ndarray, n: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(states (steps + 1, n, d), actions (steps, n), NaN where none was taken) of a reply."""
    x = rows.reshape(steps + 1, n, rows.shape[1])
    actions = np.where(x[:steps, :, -1] > 0, x[:steps, :, -2], np.nan)
    return np.ascontiguousarray(x[:, :, :-2]), actions


def encode_rollout_samples(
    states: np.ndarray, actions: np.ndarray, successors: np.ndarray
) -> np.ndarray:
    """Rows [s_t, a_t, taken, P(s_t, a_1), ..., P(s_t, a_A)] of a ``reply: samples``
    roll-out: the ``reply: states`` rows with every visited state's successors (steps + 1,
    A, n, d) appended (``policies.greedy_rollout_successors``)."""
    H1, A, n, d = successors.shape
    succ = successors.transpose(0, 2, 1, 3).reshape(H1 * n, A * d)
    return np.concatenate([encode_rollout_reply(states, actions), succ], axis=1)


def decode_rollout_samples(
    rows: np.ndarray, n: int, steps: int, n_actions: int, state_dim: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(states (steps + 1, n, d), actions (steps, n), successors (steps + 1, A, n, d)) of
    a ``reply: samples`` roll-out."""
    d = state_dim
    if rows.shape[1] != (n_actions + 1) * d + 2:
        raise ValueError(
            f"rollout: a 'samples' reply has (A + 1) d + 2 = {(n_actions + 1) * d + 2} "
            f"columns for A = {n_actions}, d = {d}; got {rows.shape[1]}"
        )
    states, actions = decode_rollout_reply(rows[:, : d + 2], n, steps)
    succ = rows[:, d + 2 :].reshape(steps + 1, n, n_actions, d).transpose(0, 2, 1, 3)
    return states, actions, np.ascontiguousarray(succ)


def encode_rollout_rewards(rewards: np.ndarray, first_actions: np.ndarray) -> np.ndarray:
    """Rows of a ``reply: rewards`` roll-out: (steps + 2, n) — the actions at the starts
    (0 where none was taken), whether one was (1/0), then the per-step rewards (steps, n)."""
    taken = ~np.isnan(first_actions)
    return np.concatenate(
        [np.where(taken, first_actions, 0.0)[None], taken[None].astype(float), rewards]
    )


def decode_rollout_rewards(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rewards (steps, n), first actions (n,), NaN where none was taken) of that reply."""
    return np.ascontiguousarray(rows[2:]), np.where(rows[1] > 0, rows[0], np.nan)
