"""Request/response of float64 batches over two topics.

common_interfaces has no service type with float arrays, and custom .srv
files cannot be built here, so a call is a pair of topics, both
``std_msgs/msg/Float64MultiArray`` with the batch layout of
:mod:`cst_ros.ros.arrays`, QoS reliable / volatile / keep-last ``depth``.

Wire protocol (tags are ``layout.dim[2:]``: size 1, stride 1)
-------------------------------------------------------------
request   shape (n, d), data row-major; tags ``['request_id:<uuid>:<seq>']``
reply     shape (n, k), data row-major; tags ``['request_id:<uuid>:<seq>']``
error     shape (0, 0), no data;  tags ``['request_id:<uuid>:<seq>', 'error:<reason>']``
ping      shape (0, 0), no data;  tags ``['request_id:<uuid>:<seq>', 'ping']``
pong      shape (0, 0), no data;  tags ``['request_id:<uuid>:<seq>', 'pong']``

Nodes use it through a :class:`cst_ros.ros.messages.ArrayRpc` spec
(:func:`serve`, :func:`client`): the spec names the pair and documents the rows, so a
real ``.srv`` could replace the topic pair without touching the nodes.

``<uuid>`` is 32 hex digits chosen by each client, ``<seq>`` a decimal
counter. The server copies the request id tag verbatim into its reply. Every
client receives all replies and keeps only those carrying its uuid, so any
number of clients (threads or processes) can share one server. With several
servers on the same topics each request gets several replies; the first one
wins, the rest are dropped.
"""

from __future__ import annotations

import atexit
import collections
import itertools
import random
import threading
import time
import traceback
import uuid
import weakref
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from numpy.typing import ArrayLike
from rclpy.callback_groups import CallbackGroup
from rclpy.context import Context
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, ShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from cst_ros.core._validation import MAX_ABS, as_batch
from cst_ros.ros import sent
from cst_ros.ros.arrays import batch_to_msg, msg_tags, msg_to_batch
from cst_ros.ros.messages import RPC_DEPTH, ArrayRpc, rpc_qos
from cst_ros.ros.node import CstNode
from cst_ros.ros.throttle import ThrottledLog

REQUEST_ID_PREFIX = "request_id:"
ERROR_PREFIX = "error:"
PING_TAG = "ping"
PONG_TAG = "pong"
# Each blocking query() keeps one request in flight, so this covers 64
# concurrent callers (threads, processes); the server answers the 65th
# waiting request with 'busy: ...' (ArrayRpcServer).
QUEUE_LIMIT = 64
# QoS depth of both RPC topics: 0 = keep all (cst_ros.ros.messages.rpc_qos)
DEFAULT_DEPTH = RPC_DEPTH
# History of a server's request subscription when a keep-last depth is asked
# for (see ArrayRpcServer).
INTAKE_DEPTH = 1024
# Requests that may wait for all clients together, in queue_limit's: a bound on memory
ALL_QUEUES = 4
_MAX_REASON = 1000
# While matched but not yet answered, a ping is repeated this often: a reader
# can see the server's writer before that writer has matched it, so the
# first ping may be lost on a volatile topic.
_PING_RESEND_S = 0.1
# Safety net for middlewares without matched events: re-check the matched
# counts at least this often while waiting. Fast DDS sends the events, so
# normally the wait ends as soon as discovery completes.
_RECHECK_S = 0.25
# A request whose reply has not come after this long is sent again with the same request
# id (then after twice as long, ...): a lost request or reply costs one interval, not the
# caller's whole timeout. Servers are pure functions of the request, so answering a
# repeated id again is harmless; the client keeps the first reply and drops the rest.
DEFAULT_RETRY_S = 2.0
# A client with retry_busy asks again after a 'busy' reply this long after it, doubling up
# to _BUSY_MAX_S (randomised by 0.5-1x so that clients told at once do not return at once)
_BUSY_FIRST_S, _BUSY_MAX_S = 0.05, 1.0
# A wait that ends this much later than asked: the client's own process was stopped
_OVERSLEPT_S = 1.0

# Set by begin_shutdown(): the process is stopping (see cst_ros.ros.runner).
_shutting_down = threading.Event()


def begin_shutdown() -> None:
    """The process is shutting down: queries in flight and new ones never return.

    A worker thread waiting for a reply is parked instead of getting ``RpcError('client
    closed')``, which it would report as a failed run while the process merely stops;
    daemon threads parked this way end with the process.
    """
    _shutting_down.set()


def _park() -> None:
    threading.Event().wait()  # never set: the thread waits for the process to exit


class RpcError(RuntimeError):
    """The server answered with an error reply; ``reason`` is its text."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


def _status_msg(request_id: str, status: str) -> Float64MultiArray:
    return batch_to_msg(np.empty((0, 0)), tags=[request_id, status], allow_empty=True)


def _find_request_id(msg: Float64MultiArray) -> str | None:
    # Searched in all dims, not only the tags, so that even a request with a
    # broken layout gets its error reply.
    for d in msg.layout.dim:
        if d.label.startswith(REQUEST_ID_PREFIX):
            return d.label
    return None


class ArrayRpcServer:
    """Serve ``handler`` on ``request_topic``, answering on ``reply_topic``.

    Requests are taken off the wire by a small hidden intake node
    (``_cst_rpc_server_<hex>``, same context and participant as ``node``) spun
    on a thread of its own, so they are drained even while ``node``'s executor
    is busy: up to ``queue_limit`` requests per client wait in the server's own queues
    (served in turn, one request of each client at a time), and a
    request that finds the queue full is answered at once with the error
    ``busy: ...`` instead of being dropped silently by DDS's keep-last
    history. The handler itself runs in ``node``'s executor (a guard
    condition in ``callback_group``), serialized with the node's other
    callbacks as before. Pings are answered by the intake thread.

    Parameters
    ----------
    node : rclpy.node.Node
    request_topic, reply_topic : str
        Resolved by ``node`` (namespace and remaps apply).
    handler : callable
        ``handler(states: ndarray (n, d)) -> ndarray (n, k)``. ``states`` is
        finite with ``1 <= n <= MAX_ROWS`` and ``|x| <= max_abs``; the handler
        checks ``d`` itself and raises ``ValueError`` with a reason for bad
        input. Any exception becomes an error reply and a log line; the server
        keeps serving.
    callback_group : CallbackGroup, optional
        Default: the node's (mutually exclusive, so calls are serialized). With
        a ``ReentrantCallbackGroup`` the handler must be thread-safe.
    depth : int
        QoS depth of both topics (0: keep all).
    queue_limit : int
        How many requests may wait; one more is answered ``busy``.
    max_abs : float or None
        Magnitude bound of every request value (default
        :data:`cst_ros.core._validation.MAX_ABS`); None: only finiteness.
    with_tags : bool
        Call ``handler(states, tags)`` with the request's tags other than its id (a
        request's parameters, e.g. a roll-out's), and let the reply have any number of
        rows; default: ``handler(states)``, one reply row per request row.
    """

    def __init__(
        self,
        node: Node,
        request_topic: str,
        reply_topic: str,
        handler: Callable[[np.ndarray], np.ndarray],
        callback_group: CallbackGroup | None = None,
        *,
        depth: int = DEFAULT_DEPTH,
        queue_limit: int = QUEUE_LIMIT,
        max_abs: float | None = MAX_ABS,
        with_tags: bool = False,
    ):
        self._node = node
        self._handler = handler
        self._with_tags = with_tags
        self._log = node.get_logger()
        self._throttled = ThrottledLog(self._log)
        self._queue_limit = queue_limit
        self._max_abs = max_abs
        # one queue per client (the <uuid> of its request ids), served in turn: a client
        # that floods the server fills its own queue and is told 'busy', while another
        # client's request waits behind at most one request of each other client
        self._queues: dict[str, collections.deque] = {}
        self._turns: collections.deque = collections.deque()  # clients with requests waiting
        self._lock = threading.Lock()
        self._closed = False
        self.served = 0
        self.rejected = 0
        self.busy = 0
        # counted as a CstNode's are, whatever node serves (cst_ros.ros.sent)
        self._publisher = sent.counted(
            node.create_publisher(
                Float64MultiArray, reply_topic, rpc_qos(depth), callback_group=callback_group
            )
        )
        self._work = node.create_guard_condition(self._process, callback_group=callback_group)
        self.reply_topic = self._publisher.topic_name
        self.request_topic = node.resolve_topic_name(request_topic)
        # use_global_arguments=False: the name is resolved already, command-line
        # remaps must not apply twice.
        self._intake = CstNode(
            f"_cst_rpc_server_{uuid.uuid4().hex[:12]}",
            context=node.context,
            use_global_arguments=False,
            start_parameter_services=False,
        )
        # A burst from many clients arrives faster than one take per wake-up: the
        # intake's own history is deeper than the queue, so nothing is lost before the
        # intake can answer 'busy' (measured: a burst of 101 requests into a 64-deep
        # intake history lost its oldest requests without any reply).
        self._subscription = self._intake.create_subscription(
            Float64MultiArray,
            self.request_topic,
            self._on_request,
            rpc_qos(depth if depth == 0 else max(depth, INTAKE_DEPTH)),
        )
        self._wake = self._intake.create_guard_condition(lambda: None)
        self._executor = SingleThreadedExecutor(context=node.context)
        self._executor.add_node(self._intake)
        self._thread = threading.Thread(
            target=self._spin, daemon=True, name=f"rpc-server-{self.request_topic}"
        )
        self._thread.start()
        _live_servers.add(self)

    # -- intake thread -----------------------------------------------------
    def _spin(self) -> None:
        while not self._closed and self._intake.context.ok():
            try:
                self._executor.spin_once()
            except (ExternalShutdownException, ShutdownException):
                return
            except Exception:  # noqa: BLE001 - context torn down under us: leave quietly
                if self._closed or not self._intake.context.ok():
                    return
                self._throttled.error(
                    "intake",
                    f"{self.request_topic}: intake failed:\n{traceback.format_exc().rstrip()}",
                )

    def _on_request(self, msg: Float64MultiArray) -> None:
        request_id = _find_request_id(msg)
        if request_id is None:
            self.rejected += 1
            self._throttled.warning(
                "no-id",
                f"{self.request_topic}: dropped a request without a "
                f"'{REQUEST_ID_PREFIX}<uuid>:<seq>' tag (nobody to answer)",
            )
            return
        if PING_TAG in msg_tags(msg):
            self._publish(_status_msg(request_id, PONG_TAG))
            return
        caller = request_id[len(REQUEST_ID_PREFIX) :].rsplit(":", 1)[0]
        with self._lock:
            queue = self._queues.get(caller)
            waiting = sum(len(q) for q in self._queues.values())
            # per client, and for all clients together (memory)
            full = (queue is not None and len(queue) >= self._queue_limit) or (
                waiting >= ALL_QUEUES * self._queue_limit
            )
            if not full:
                if queue is None:
                    queue = self._queues[caller] = collections.deque()
                    self._turns.append(caller)
                queue.append((request_id, msg))
        if full:
            self.busy += 1
            reason = (
                f"busy: request queue full ({self._queue_limit} requests waiting); retry later"
            )
            self._throttled.warning(
                "busy", f"{self.request_topic}: answered {request_id} with {reason}"
            )
            self._publish(_status_msg(request_id, ERROR_PREFIX + reason))
            return
        self._work.trigger()

    # -- node's executor ---------------------------------------------------
    def _process(self) -> None:
        with self._lock:
            if not self._turns:
                return
            caller = self._turns.popleft()
            queue = self._queues[caller]
            request_id, msg = queue.popleft()
            if queue:
                self._turns.append(caller)  # its next request after the other clients'
            else:
                del self._queues[caller]
            more = bool(self._turns)
        if more:  # one request per wake-up, so the node's other callbacks interleave
            self._work.trigger()
        try:
            self._serve(request_id, msg)
        except Exception:  # noqa: BLE001 - last line of defence: the node keeps serving
            self._throttled.error(
                "serve",
                f"{self.request_topic}: failed to answer "
                f"{request_id}:\n{traceback.format_exc().rstrip()}",
            )

    def _serve(self, request_id: str, msg: Float64MultiArray) -> None:
        try:
            states = msg_to_batch(msg, max_abs=self._max_abs)
        except ValueError as exc:
            return self._reject(request_id, f"bad request: {exc}")
        try:
            if self._with_tags:
                tags = [t for t in msg_tags(msg) if not t.startswith(REQUEST_ID_PREFIX)]
                result = self._handler(states, tags)
            else:
                result = self._handler(states)
        except ValueError as exc:
            return self._reject(request_id, str(exc))
        except Exception as exc:  # a handler bug must not kill the node
            self._log.error(
                f"{self.request_topic}: handler failed on request {request_id}:\n"
                f"{traceback.format_exc().rstrip()}"
            )
            return self._reject(
                request_id, f"internal error: {type(exc).__name__}: {exc}", log=False
            )
        try:
            rows = None if self._with_tags else states.shape[0]
            reply = batch_to_msg(as_batch("handler result", result, rows=rows), tags=[request_id])
        except ValueError as exc:
            self._log.error(
                f"{self.request_topic}: handler returned a bad result for "
                f"{states.shape} states: {exc}"
            )
            return self._reject(request_id, f"internal error: {exc}", log=False)
        self._publish(reply)
        self.served += 1

    def _publish(self, msg: Float64MultiArray) -> None:
        if not self._closed:
            self._publisher.publish(msg)

    def _reject(self, request_id: str, reason: str, log: bool = True) -> None:
        reason = reason[:_MAX_REASON]
        self.rejected += 1
        if log:
            # keyed by the reason: a flood of one bad request logs once per period,
            # a different mistake still gets its own line
            self._throttled.warning(
                reason, f"{self.request_topic}: rejected request {request_id}: {reason}"
            )
        self._publish(_status_msg(request_id, ERROR_PREFIX + reason))

    def destroy(self) -> None:
        """Stop the intake thread and remove the server's entities (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._queues.clear()
            self._turns.clear()
        _live_servers.discard(self)
        try:
            self._wake.trigger()
        except Exception as exc:  # noqa: BLE001 - expected once the context is shut down
            if self._node.context.ok():  # anything else is worth a line
                self._log.warning(f"{self.request_topic}: could not wake the intake: {exc}")
        self._thread.join(timeout=5.0)
        for step in (
            self._executor.shutdown,
            self._intake.destroy_node,
            lambda: self._node.destroy_guard_condition(self._work),
            lambda: self._node.destroy_publisher(self._publisher.publisher),
        ):
            try:
                step()
            except Exception as exc:  # noqa: BLE001 - expected once node or context is gone
                if self._node.context.ok():  # anything else is worth a line
                    self._log.warning(f"{self.request_topic}: destroy: {exc}")


_live_servers: weakref.WeakSet[ArrayRpcServer] = weakref.WeakSet()


@atexit.register
def _close_live_servers() -> None:
    # Like the clients: an intake thread inside rcl's wait at interpreter
    # finalization aborts the process.
    for server in list(_live_servers):
        server.destroy()


# Standalone clients of one process share one private context, i.e. one DDS
# participant: a new participant can take up to one Fast DDS announcement
# period (3 s) to discover the others, an extra node in a known one does not.
# The context and an idle anchor node in it stay for the life of the process: rmw_fastrtps
# deletes the participant with the last node of a context, and Fast DDS 2.14 can busy-wait
# in that deletion for ever with the GIL held (eProsima/Fast-DDS#6513; a test process hung
# so in a client's close, as a node's stop did in cst_ros.ros.runner): a process that
# opens and closes many clients now deletes its participant once, at exit.
_contexts_lock = threading.Lock()
_contexts: dict = {}  # domain_id -> (Context, anchor node)
_live_clients: weakref.WeakSet[ArrayRpcClient] = weakref.WeakSet()


def _acquire_context(domain_id: int | None) -> Context:
    with _contexts_lock:
        entry = _contexts.get(domain_id)
        if entry is None or not entry[0].ok():
            context = Context()
            rclpy.init(args=[], context=context, domain_id=domain_id)
            anchor = CstNode(
                f"_cst_rpc_anchor_{uuid.uuid4().hex[:12]}",
                context=context,
                use_global_arguments=False,
                start_parameter_services=False,
            )
            entry = _contexts[domain_id] = (context, anchor)
        return entry[0]


@atexit.register
def _close_live_clients() -> None:
    # A client thread still inside rcl's wait when the interpreter finalizes
    # aborts the process ("terminate called without an active exception").
    for client in list(_live_clients):
        client.close()


class _Pending:
    __slots__ = ("event", "reply")

    def __init__(self):
        self.event = threading.Event()
        self.reply: Float64MultiArray | None = None


class ArrayRpcClient:
    """Blocking client of an :class:`ArrayRpcServer`; thread-safe.

    The client always spins its own small hidden node in its own executor
    thread, so its replies are processed whatever the caller does:

    * standalone (``node=None``): the node lives in a private rclpy context
      (shared by the standalone clients of the process, apart from the
      default context), usable from a plain Python program without
      ``rclpy.init``; clients still open at exit are closed then;
    * inside a node (``node=...``): the helper node shares ``node``'s context
      (and DDS participant), and the topic names are resolved by ``node``
      (its namespace and remaps). ``query`` may then be called from any
      callback of any executor spinning ``node``, single- or multi-threaded,
      without deadlock: it waits on a ``threading.Event`` that the client's
      own thread sets, never on the caller's executor. It does block the
      calling callback (and its callback group) for up to ``timeout``.

    Parameters
    ----------
    request_topic, reply_topic : str
    node : rclpy.node.Node, optional
    depth : int
        Queue depth of both topics.
    domain_id : int, optional
        Standalone only; default ``ROS_DOMAIN_ID``.
    retry : float
        Seconds after which an unanswered request is sent again, same request id
        (doubling each time); 0 = never.
    retry_busy : bool
        Ask again after a ``busy`` reply (a full server queue), after 0.05 s, doubling
        up to 1 s, randomised, until the query's timeout; default: raise ``RpcError``.
    """

    def __init__(
        self,
        request_topic: str,
        reply_topic: str,
        *,
        node: Node | None = None,
        depth: int = DEFAULT_DEPTH,
        domain_id: int | None = None,
        retry: float = DEFAULT_RETRY_S,
        retry_busy: bool = False,
    ):
        self.retry = retry
        self.retries = 0  # requests sent again so far
        self.retry_busy = retry_busy
        self.busy_retries = 0  # 'busy' replies asked again so far
        self._uuid = uuid.uuid4().hex
        self._prefix = f"{REQUEST_ID_PREFIX}{self._uuid}:"
        self._seq = itertools.count()
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)  # matched counts or pong
        self._pending: dict = {}
        self._connected = False
        self._closed = False
        if node is None:
            context = _acquire_context(domain_id)
        else:
            context = node.context
            request_topic = node.resolve_topic_name(request_topic)
            reply_topic = node.resolve_topic_name(reply_topic)
        # use_global_arguments=False: names are already resolved, command
        # line remaps must not be applied a second time.
        self._node = CstNode(
            f"_cst_rpc_client_{self._uuid[:12]}",
            context=context,
            use_global_arguments=False,
            start_parameter_services=False,
        )
        self._publisher = self._node.counted_publisher(
            Float64MultiArray,
            request_topic,
            rpc_qos(depth),
            event_callbacks=PublisherEventCallbacks(matched=self._on_matched),
        )
        self._subscription = self._node.create_subscription(
            Float64MultiArray,
            reply_topic,
            self._on_reply,
            rpc_qos(depth),
            event_callbacks=SubscriptionEventCallbacks(matched=self._on_matched),
        )
        self.request_topic = self._publisher.topic_name
        self.reply_topic = self._subscription.topic_name
        # before the first request: the bag check tells this run's requests by it
        sent.note_client(self.request_topic, self._uuid)
        self._wake = self._node.create_guard_condition(lambda: None)
        self._executor = SingleThreadedExecutor(context=context)
        self._executor.add_node(self._node)
        self._thread = threading.Thread(
            target=self._spin, daemon=True, name=f"rpc-client-{self._uuid[:8]}"
        )
        self._thread.start()
        _live_clients.add(self)

    # -- executor thread ---------------------------------------------------
    def _spin(self) -> None:
        try:
            while not self._closed and self._node.context.ok():
                self._executor.spin_once()
        except (ExternalShutdownException, ShutdownException):
            pass  # context shut down (e.g. Ctrl-C): queries time out or see close()
        except Exception:
            # rcl errors ("failed to initialize wait set", invalid context) are expected
            # only while the client or its context is going away; anything else is a bug
            if not self._closed and self._node.context.ok():
                raise

    def _on_matched(self, _status) -> None:
        with self._lock:
            if not self._is_matched():
                self._connected = False  # server gone: ping again before the next query
            self._changed.notify_all()

    def _on_reply(self, msg: Float64MultiArray) -> None:
        request_id = _find_request_id(msg)
        if request_id is None or not request_id.startswith(self._prefix):
            return  # another client's reply
        try:
            seq = int(request_id[len(self._prefix) :])
        except ValueError:
            return
        with self._lock:
            self._connected = True
            pending = self._pending.pop(seq, None)
            self._changed.notify_all()
        if pending is not None:
            pending.reply = msg
            pending.event.set()

    # -- caller side -------------------------------------------------------
    def _is_matched(self) -> bool:
        return (
            self._publisher.get_subscription_count() > 0
            and self._subscription.get_publisher_count() > 0
        )

    def _request_id(self) -> tuple:
        seq = next(self._seq)
        return seq, f"{self._prefix}{seq}"

    def wait_for_server(self, timeout: float = 5.0) -> bool:
        """Wait until a server answers a ping; False after ``timeout`` seconds.

        Waits on matched events of both topics, then pings until the pong
        arrives (which proves the reply path has matched too).
        """
        deadline = time.monotonic() + timeout
        last_ping = -float("inf")
        with self._lock:
            while not self._connected:
                if self._closed:
                    return False
                now = time.monotonic()
                if now >= deadline:
                    return False
                wait = _RECHECK_S
                if self._is_matched():
                    if now - last_ping >= _PING_RESEND_S:
                        _, request_id = self._request_id()
                        self._publisher.publish(_status_msg(request_id, PING_TAG))
                        last_ping = now
                    wait = _PING_RESEND_S - (now - last_ping)
                self._changed.wait(min(wait, deadline - now))
            return True

    def query(
        self,
        states: ArrayLike,
        timeout: float = 5.0,
        tags: tuple[str, ...] = (),
        reply_rows: int | None = -1,
    ) -> np.ndarray:
        """Send ``states`` (n, d) and return the server's result (n, k).

        Waits for the server first if it has not answered yet. ``timeout``
        (seconds) covers both.  ``tags`` go with the request after its id (for a
        server ``with_tags``); ``reply_rows`` is the number of rows the reply must
        have (default -1: n; None: any).

        Raises
        ------
        ValueError
            ``states`` is not 2-D (contents are validated by the server).
        RpcError
            The server's error reply (reason in ``.reason``) or client closed; with
            ``retry_busy`` a ``busy`` reply is retried until ``timeout``.
        TimeoutError
            No server, or no reply within ``timeout``.
        """
        x = as_batch("states", states, allow_empty=True, check_finite=False)
        if _shutting_down.is_set():
            _park()
        deadline = time.monotonic() + timeout
        backoff = _BUSY_FIRST_S
        while True:
            try:
                return self._query_once(x, timeout, deadline, tags, reply_rows)
            except RpcError as exc:
                left = deadline - time.monotonic()
                if not (self.retry_busy and exc.reason.startswith("busy:")) or left <= 0:
                    raise
            # the server was full (another client's flood): ask again, later and later
            self.busy_retries += 1
            time.sleep(min(left, backoff * random.uniform(0.5, 1.0)))
            backoff = min(2 * backoff, _BUSY_MAX_S)

    def _query_once(self, x, timeout, deadline, tags, reply_rows) -> np.ndarray:
        if not self._connected and not self.wait_for_server(timeout):
            raise TimeoutError(
                f"no ArrayRpcServer answered on {self.request_topic} -> "
                f"{self.reply_topic} within {timeout:g} s"
            )
        # from here on every step is quick but the waits: time beyond them means this
        # process was stopped (SIGSTOP, a debugger), from some moment on; that time is not
        # the server's (whose reply may be on its way), so it is given back to the query
        mark, expected = time.monotonic(), 0.0
        seq, request_id = self._request_id()
        pending = _Pending()
        with self._lock:
            if self._closed:
                raise RpcError("client closed")
            self._pending[seq] = pending
        msg = batch_to_msg(x, tags=[request_id, *tags], allow_empty=True, check_finite=False)
        self._publisher.publish(msg)
        interval = self.retry

        def stopped_since_mark() -> bool:
            """Give the time since ``mark`` back to the query if this process was stopped
            during it (when the stop began is not known); True if the reply came."""
            nonlocal deadline, mark, expected
            now = time.monotonic()
            if now - mark - expected > _OVERSLEPT_S:
                deadline += now - mark
                if pending.event.is_set():
                    return True
            mark, expected = now, 0.0
            return False

        while True:
            if stopped_since_mark():
                break
            remaining = deadline - time.monotonic()
            wait = max(0.0, remaining if interval <= 0 else min(remaining, interval))
            mark, expected = time.monotonic(), wait
            if pending.event.wait(wait) or stopped_since_mark():
                break
            if _shutting_down.is_set():
                _park()
            if time.monotonic() >= deadline:
                with self._lock:
                    self._pending.pop(seq, None)
                raise TimeoutError(
                    f"no reply to {x.shape} request {seq} on "
                    f"{self.request_topic} within {timeout:g} s"
                )
            with self._lock:
                if self._closed:
                    break
                self.retries += 1
            self._publisher.publish(msg)  # the same request id: the first reply wins
            interval *= 2
        if pending.reply is None:
            if _shutting_down.is_set():
                _park()
            raise RpcError("client closed")
        for tag in msg_tags(pending.reply):
            if tag.startswith(ERROR_PREFIX):
                raise RpcError(tag[len(ERROR_PREFIX) :])
        return msg_to_batch(pending.reply, rows=x.shape[0] if reply_rows == -1 else reply_rows)

    def close(self) -> None:
        """Stop the client thread and destroy its node (a standalone client's shared context
        stays for the process: see ``_acquire_context``)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            pending, self._pending = self._pending, {}
            self._changed.notify_all()
        for p in pending.values():
            p.event.set()  # reply None -> RpcError('client closed'), or parked at shutdown
        try:
            self._wake.trigger()
        except Exception as exc:  # noqa: BLE001 - expected once the context is shut down
            if self._node.context.ok():  # anything else is worth a line
                self._node.get_logger().warning(f"{self.request_topic}: close: {exc}")
        self._thread.join()
        self._executor.shutdown()
        self._node.destroy_node()
        _live_clients.discard(self)

    def __enter__(self) -> ArrayRpcClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- the interface the nodes use: an ArrayRpc spec of cst_ros.ros.messages ---------------------
# Nodes call only these two, so that a real .srv (rclpy create_service / create_client with
# a request and response built from the same spec) could replace the topic pair.
def serve(
    node: Node,
    spec: ArrayRpc,
    handler: Callable[[np.ndarray], np.ndarray],
    *,
    prefix: str | None = None,
    **kwargs: Any,
) -> ArrayRpcServer:
    """Serve ``spec`` in ``node`` (topics ``<prefix or spec.name>/request`` -> ``/reply``);
    ``kwargs`` as for :class:`ArrayRpcServer`."""
    request, reply = spec.topics(prefix)
    return ArrayRpcServer(node, request, reply, handler, **kwargs)


def client(
    spec: ArrayRpc, node: Node | None = None, *, prefix: str | None = None, **kwargs: Any
) -> ArrayRpcClient:
    """A blocking client of ``spec`` (topics under ``prefix`` instead of ``spec.name``, e.g.
    ``source/model``); ``kwargs`` as for :class:`ArrayRpcClient`."""
    request, reply = spec.topics(prefix)
    return ArrayRpcClient(request, reply, node=node, **kwargs)
