"""``bag_recorder``: record every topic of the ROS graph into one MCAP bag.

The node polls the graph and subscribes, as raw CDR, to every topic that has
a publisher and passes the include/exclude filters -- also to topics that
appear later, to ``/rosout``, diagnostics and to service introspection topics
(``<service>/_service_event``).  Like ``ros2 bag record`` it requests the QoS
that all current publishers offer (reliable only if all are reliable,
transient-local only if all are, so latched messages are received too) and
stores the publishers' QoS in the channel metadata for playback.

Receive time (``log_time``) is the middleware's reception timestamp and send
time (``publish_time``) the publisher's source timestamp, both from the
message info rclpy hands to two-argument callbacks -- the same values rosbag2
Jazzy records.

Callbacks only enqueue; a writer thread owns the :class:`BagWriter` (chunk
compression releases the GIL), so the executor keeps taking messages while
chunks are compressed and written.  SIGINT/SIGTERM stop recording, take what
the middleware already delivered, and finish the file (summary + metadata).

Its parameters (``output``, ``bag_name``, ``include``, ``exclude``, ``services``, ``depth``,
``poll_period``, ``chunk_size``, ``compression``, ``flush_interval``) are described in
``msg_docs/bags.md`` ("bag_recorder parameters").
"""

from __future__ import annotations

# isort: off
# first, before the heavy imports: a stop request meanwhile is remembered, not raised
from cst_ros.ros import early_signals  # noqa: F401
# isort: on

import errno
import importlib
import json
import queue
import re
import sys
import threading
import time
from collections.abc import Sequence
from datetime import datetime
from functools import partial
from pathlib import Path
from typing import Any

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.event_handler import SubscriptionEventCallbacks, UnsupportedEventTypeError
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cst_ros.ros.node import CstNode
from cst_ros.ros.runner import limit_teardown, ros_session, spin_until_stopped
from cst_ros.ros.usage import help_requested, node_help

from .counts import RECORDER_METADATA
from .reader import SERVICE_EVENT_SUFFIX
from .schema import type_hash as installed_type_hash
from .writer import DEFAULT_CHUNK_SIZE, BagError, BagWriter, disk_text

__all__ = ["BagRecorder", "default_output", "main", "message_class", "subscription_qos"]

_STOP = object()
_DRAIN_BATCH = 1000  # most messages taken per callback, so one busy topic cannot starve others
_BACKLOG_WARNING = 20000


def default_output(bag_name: str = "") -> Path:
    """Return ``runs/<name>/<name>.mcap`` (name defaults to rosbag2's timestamp name)."""
    name = bag_name or datetime.now().strftime("rosbag2_%Y_%m_%d-%H_%M_%S")
    return Path("runs") / name / f"{name}.mcap"


def message_class(type_name: str) -> type:
    """Import the Python class of ``pkg/msg/Type`` (also ``srv``/``action`` derived types).

    Raises
    ------
    ImportError
        If the interface package is not installed for Python.
    """
    parts = type_name.split("/")
    if len(parts) != 3:
        raise ImportError(f"type name {type_name!r} is not pkg/namespace/Type")
    package, namespace, name = parts
    module = importlib.import_module(f"{package}.{namespace}")
    try:
        return getattr(module, name)
    except AttributeError:
        raise ImportError(f"{package}.{namespace} has no type {name}") from None


def subscription_qos(publisher_profiles: Sequence[QoSProfile], depth: int = 0) -> QoSProfile:
    """Return the QoS to request from these publishers (rosbag2's adapt_request_to_offers).

    Reliable only if every publisher is reliable and transient-local only if
    every publisher is, so the subscription matches all of them and still gets
    latched messages when it can.
    """
    reliable = bool(publisher_profiles) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in publisher_profiles
    )
    latched = bool(publisher_profiles) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in publisher_profiles
    )
    if depth > 0:
        history = dict(history=HistoryPolicy.KEEP_LAST, depth=depth)
    else:
        history = dict(history=HistoryPolicy.KEEP_ALL, depth=1)
    return QoSProfile(
        **history,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def _compatible(sub: QoSProfile, pub: QoSProfile) -> bool:
    # what the subscription requests must not be stricter than what the publisher offers
    reliable, latched = ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL
    return (sub.reliability != reliable or pub.reliability == reliable) and (
        sub.durability != latched or pub.durability == latched
    )


class BagRecorder(CstNode):
    """Record all (selected) topics of the graph to an MCAP bag.

    Parameters
    ----------
    params : mapping, optional
        Values for the ROS parameters listed in the module docstring
        (``output``, ``include``, ``exclude``, ...).  They are applied as
        typed overrides, so a regex is never re-parsed as YAML the way a
        ``-p name:=value`` argument is.
    **node_kwargs
        Passed to :class:`cst_ros.ros.node.CstNode`.
    """

    def __init__(self, params: dict[str, Any] | None = None, **node_kwargs: Any):
        overrides = list(node_kwargs.pop("parameter_overrides", []))
        for key, value in (params or {}).items():
            if value is not None:
                overrides.append(Parameter(key, value=value))
        super().__init__("bag_recorder", parameter_overrides=overrides, **node_kwargs)
        p = self.declare_parameter
        # Numbers accept int or float (`-p flush_interval:=1` must not be a type error).
        number = ParameterDescriptor(dynamic_typing=True)
        out = p("output", "").value
        name = p("bag_name", "").value
        include_re = p("include", "").value
        exclude_re = p("exclude", "").value
        self._record_services = p("services", True).value
        self._depth = int(p("depth", 0, number).value)
        poll = float(p("poll_period", 0.1, number).value)
        chunk_size = int(p("chunk_size", DEFAULT_CHUNK_SIZE, number).value)
        compression = p("compression", "zstd").value
        flush_interval = float(p("flush_interval", 1.0, number).value)
        try:
            self._include = re.compile(include_re) if include_re else None
            self._exclude = re.compile(exclude_re) if exclude_re else None
        except re.error as err:
            raise BagError(f"bad topic regex: {err}") from None

        self.path = Path(out) if out else default_output(name)
        self._bag = BagWriter(
            self.path,
            chunk_size=chunk_size,
            compression=compression,
            flush_interval=flush_interval,
        )
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._subs: dict[str, Any] = {}
        self._sub_qos: dict[str, QoSProfile] = {}
        self._pub_counts: dict[str, int] = {}
        self._types: dict[str, str] = {}
        self._ignored: set = set()
        self._received = 0
        self._lost = 0
        self._lost_by_topic: dict[str, int] = {}
        self._subscribed_ns: dict[str, int] = {}
        self._matched_ns: dict[str, int] = {}
        self._publishers_seen: dict[str, set] = {}  # topic -> publishing nodes' full names
        self._write_error: str | None = None
        self.write_failed = threading.Event()
        self._closed = False
        self._writer = threading.Thread(target=self._write_loop, name="bag_writer", daemon=True)
        self._writer.start()
        filters = ", ".join(
            f"{k} {v!r}" for k, v in (("include", include_re), ("exclude", exclude_re)) if v
        )
        self.get_logger().info(
            f"Recording to {self.path}" + (f" ({filters})" if filters else " (all topics)")
        )
        self._poll_graph()
        self._timer = self.create_timer(poll, self._poll_graph)

    # -- graph ---------------------------------------------------------------------------

    def _selected(self, topic: str) -> bool:
        if topic.endswith(SERVICE_EVENT_SUFFIX) and not self._record_services:
            return False
        if self._include is not None and not self._include.search(topic):
            return False
        if self._exclude is not None and self._exclude.search(topic):
            return False
        return True

    def _poll_graph(self) -> None:
        if self._closed:
            return
        for topic, types in self.get_topic_names_and_types():
            if topic in self._ignored:
                continue
            if topic in self._subs:
                self._check_publishers(topic)
                continue
            if not self._selected(topic):
                self._ignored.add(topic)
                continue
            infos = self.get_publishers_info_by_topic(topic)
            if not infos:
                continue  # wait for a publisher: its QoS decides what to request
            self._subscribe(topic, types, infos)

    def _subscribe(self, topic: str, types: list[str], infos) -> None:
        type_name = types[0]
        if len(types) > 1:
            self.get_logger().warning(
                f"{topic} is published with several types {types}; recording {type_name}"
            )
        try:
            cls = message_class(type_name)
        except ImportError as err:
            self._ignored.add(topic)
            self.get_logger().warning(
                f"Not recording {topic}: type {type_name} is not installed here ({err})"
            )
            return
        self._note_publishers(topic, infos)
        profiles = [info.qos_profile for info in infos]
        qos = subscription_qos(profiles, self._depth)
        hashes = {str(info.topic_type_hash) for info in infos} - {"INVALID"}
        graph_hash = sorted(hashes)[0] if hashes else ""
        local_hash = installed_type_hash(type_name)
        if graph_hash and local_hash and graph_hash != local_hash:
            self.get_logger().warning(
                f"{topic}: publishers use {type_name} {graph_hash} but the installed definition "
                f"is {local_hash}; the stored schema may not match the data"
            )
        # before the subscription exists: a message sent after this moment must be in the bag
        self._subscribed_ns.setdefault(topic, time.time_ns())
        sub = self._create_sub(topic, type_name, cls, qos)
        self._subs[topic] = sub
        self._sub_qos[topic] = qos
        self._pub_counts[topic] = len(infos)
        self._types[topic] = type_name
        # the writer thread owns the bag: it creates the channel before the first message
        self._queue.put(
            partial(self._bag.add_topic, topic, type_name, profiles, graph_hash or local_hash)
        )
        self.get_logger().info(
            f"Subscribed to {topic} [{type_name}] "
            f"({qos.reliability.name.lower()}, {qos.durability.name.lower()}, "
            f"{len(infos)} publisher(s))"
        )

    def _note_publishers(self, topic: str, infos) -> None:
        # which nodes published: a bag check names those that are not of the run (rclpy
        # gives no publisher id with a message, so this is per topic, as polled)
        seen = self._publishers_seen.setdefault(topic, set())
        for info in infos:
            ns = info.node_namespace.rstrip("/")
            seen.add(f"{ns}/{info.node_name}")

    def _drain(self, sub: Any, topic: str, type_name: str, limit: int | None) -> None:
        """Queue what the subscription holds (at most ``limit`` messages)."""
        put, cls, taken = self._queue.put, sub.msg_type, 0
        with sub.handle:
            while limit is None or taken < limit:
                more = sub.handle.take_message(cls, True)
                if more is None:
                    break
                data, info = more
                received = info["received_timestamp"] or time.time_ns()
                put((topic, type_name, data, received, info["source_timestamp"] or received))
                taken += 1
        self._received += taken

    def _create_sub(self, topic: str, type_name: str, cls: type, qos: QoSProfile) -> Any:
        put = self._queue.put
        holder: list[Any] = []

        def on_message(data, info, _topic=topic, _type=type_name):
            received = info["received_timestamp"] or time.time_ns()
            put((_topic, _type, data, received, info["source_timestamp"] or received))
            self._received += 1
            # The executor hands over one message per wait (~0.4 ms of Python each); take
            # the rest of the backlog here directly, which is ~30x cheaper per message.
            self._drain(holder[0], _topic, _type, _DRAIN_BATCH)

        def on_lost(event, _topic=topic):
            self._lost += event.total_count_change
            self._lost_by_topic[_topic] = (
                self._lost_by_topic.get(_topic, 0) + event.total_count_change
            )
            self.get_logger().warning(
                f"{_topic}: the middleware lost {event.total_count_change} message(s) "
                f"({event.total_count} so far)"
            )

        def on_incompatible(event, _topic=topic):
            self.get_logger().warning(
                f"{_topic}: a publisher offers incompatible QoS ({event.last_policy_kind})"
            )

        def on_matched(event, _topic=topic):
            # a volatile publisher sends only to readers it has matched: what it sent
            # before the last match of this topic cannot be expected in the bag
            if event.current_count_change > 0:
                self._matched_ns[_topic] = time.time_ns()

        events = SubscriptionEventCallbacks(
            message_lost=on_lost, incompatible_qos=on_incompatible, matched=on_matched
        )
        try:
            sub = self.create_subscription(
                cls, topic, on_message, qos, raw=True, event_callbacks=events
            )
        except UnsupportedEventTypeError:  # an rmw without the message-lost event
            sub = self.create_subscription(cls, topic, on_message, qos, raw=True)
        holder.append(sub)
        return sub

    def _check_publishers(self, topic: str) -> None:
        # Only when the set of publishers changed: a new one may not match our request.
        count = self.count_publishers(topic)
        if count == self._pub_counts.get(topic):
            return
        self._pub_counts[topic] = count
        infos = self.get_publishers_info_by_topic(topic)
        self._note_publishers(topic, infos)
        current = self._sub_qos[topic]
        if all(_compatible(current, info.qos_profile) for info in infos):
            return
        qos = subscription_qos([info.qos_profile for info in infos], self._depth)
        self.get_logger().warning(
            f"{topic}: a new publisher does not match {current.reliability.name.lower()}/"
            f"{current.durability.name.lower()}; re-subscribing as "
            f"{qos.reliability.name.lower()}/{qos.durability.name.lower()}"
        )
        self.destroy_subscription(self._subs[topic])
        cls = message_class(self._types[topic])
        self._subs[topic] = self._create_sub(topic, self._types[topic], cls, qos)
        self._sub_qos[topic] = qos

    # -- writing -------------------------------------------------------------------------

    def _write_loop(self) -> None:
        bag = self._bag
        get = self._queue.get
        next_check = time.monotonic() + 1.0
        while True:
            try:
                item = get(timeout=0.1)
            except queue.Empty:
                # a stale chunk's flush writes too: it can be the write that fills the disk
                self._guarded(bag.flush_if_stale)
                continue
            if time.monotonic() >= next_check:
                # A growing backlog means the disk (or compression) is slower than the data.
                next_check = time.monotonic() + 5.0
                backlog = self._queue.qsize()
                if backlog > _BACKLOG_WARNING:
                    self.get_logger().warning(
                        f"{backlog} messages waiting to be written to {self.path}"
                    )
            if item is _STOP:
                return
            if type(item) is tuple:
                self._guarded(bag.write, *item)
            else:
                self._guarded(item)  # a topic to add

    def _guarded(self, write, *args) -> None:
        """``write(*args)`` unless writing already failed; a failure is logged once and
        ends the recording (the recorder ends: a run is not recorded blind)."""
        if self._write_error is not None:
            return  # keep draining so memory does not grow; the error was logged
        try:
            write(*args)
        except (OSError, BagError) as err:
            self._write_error = str(err)
            if isinstance(err, OSError) and err.errno == errno.ENOSPC:
                self._write_error += f" ({disk_text(self.path)})"
            self.get_logger().error(
                f"Writing {self.path} failed, recording stopped: {self._write_error}"
            )
            self.write_failed.set()

    @property
    def message_count(self) -> int:
        """Messages received so far (written or queued)."""
        return self._received

    def take_pending(self, executor: Executor, timeout: float = 1.0) -> int:
        """Spin until the middleware has nothing more to deliver (or ``timeout``).

        Returns the number of messages taken.
        """
        start_count = self._received
        deadline = time.monotonic() + timeout
        idle_rounds = 0
        while time.monotonic() < deadline and idle_rounds < 3:
            before = self._received
            executor.spin_once(timeout_sec=0.02)
            idle_rounds = idle_rounds + 1 if self._received == before else 0
        # spin_once runs one callback, maybe the graph timer: three idle rounds do not prove
        # that every subscription is empty (a run's last /target/fvi_transfer/psi, already
        # acknowledged, was missing from a bag). Take what each one still holds directly.
        for topic, sub in list(self._subs.items()):
            self._drain(sub, topic, self._types[topic], None)
        return self._received - start_count

    def close(self) -> None:
        """Stop subscribing, write what is queued, and finish the bag file."""
        if self._closed:
            return
        self._closed = True
        self._timer.cancel()
        for sub in self._subs.values():
            self.destroy_subscription(sub)
        self._subs.clear()
        self._queue.put(_STOP)
        self._writer.join()
        try:
            # one MCAP record, written whole here or (killed recorder) not at all
            self._bag.add_metadata(
                RECORDER_METADATA,
                {
                    "complete": "true",
                    "messages_received": str(self._received),
                    "messages_written": str(self._bag.message_count),
                    "messages_lost": str(self._lost),
                    "lost_by_topic": json.dumps(self._lost_by_topic, sort_keys=True),
                    "subscribed_ns": json.dumps(self._subscribed_ns, sort_keys=True),
                    "matched_ns": json.dumps(self._matched_ns, sort_keys=True),
                    "publishers": json.dumps(
                        {t: sorted(n) for t, n in self._publishers_seen.items()}, sort_keys=True
                    ),
                    "write_error": self._write_error or "",
                },
            )
            self._bag.update_metadata(custom_data={"cst_ros.messages_lost": str(self._lost)})
        except (OSError, BagError) as err:
            self.get_logger().error(f"Could not write the recording record to {self.path}: {err}")
        try:
            self._bag.close()
        except OSError as err:
            self.get_logger().error(f"Could not finish {self.path}: {err}")
            return
        counts = self._bag.topic_counts
        size = self.path.stat().st_size if self.path.exists() else 0
        lost = f", {self._lost} reported lost by the middleware" if self._lost else ""
        if self._write_error is not None:
            lost += f"; writing stopped early: {self._write_error}"
        self.get_logger().info(
            f"Stopped: {self._bag.message_count} messages on {len(counts)} topics written to "
            f"{self.path} ({size / 1e6:.2f} MB){lost}"
        )


def main(
    argv: Sequence[str] | None = None,
    params: dict[str, Any] | None = None,
    prog: str = "bag_recorder",
) -> int:
    """Run ``bag_recorder`` until SIGINT/SIGTERM; return the exit code.

    Parameters
    ----------
    argv : sequence of str, optional
        Command line incl. ROS arguments (default ``sys.argv``).
    params : mapping, optional
        Parameter values for :class:`BagRecorder` (``output``, ``include``, ...).
    prog : str
        The name an error line starts with (``<prog>: error: ...``, docs/cli.md).
    """
    args = list(sys.argv if argv is None else argv)
    if help_requested(args):  # the usage, and no recording started
        print(node_help("bag_recorder", __doc__, experiment=False))
        return 0
    # the one shutdown path (cst_ros.ros.runner): a signal ends the spin loop and the file
    # is finished below; rclpy's default handler would shut the context down under our feet
    with ros_session(args) as stop:
        node = None
        try:
            try:
                node = BagRecorder(params)
            except BagError as err:
                print(f"{prog}: error: {err}", file=sys.stderr)
                return 1
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            spin_until_stopped(executor, stop, 0.1, until=node.write_failed.is_set)
            if node.write_failed.is_set():
                return 1  # the one line is the last one, after close() (finally)
            node.get_logger().info("Stop requested; taking the messages already delivered")
            node.take_pending(executor)
            return 0
        finally:
            if node is not None:
                node.close()
                limit_teardown()  # the bag is finished: nothing is lost by a hard exit now
                node.destroy_node()
                if node.write_failed.is_set():
                    print(
                        f"{prog}: error: writing {node.path} failed: {node._write_error}",
                        file=sys.stderr,
                        flush=True,
                    )


if __name__ == "__main__":
    sys.exit(main())
