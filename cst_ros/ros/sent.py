"""Per-topic counts of what this process published, latched on ``/cst_ros/sent``.

A bag can only prove that nothing was lost if it also says what was sent: every
cst_ros process (the nodes through :func:`cst_ros.ros.runner.run_node`, the
``cst-ros launch`` monitor) counts, per topic, the messages its rclpy publishers
sent, and reports the counts as one ``diagnostic_msgs/DiagnosticStatus``:

* ``name``: the node's fully qualified name, ``hardware_id``: ``pid <pid>``;
* ``message``: ``final`` (sent at a clean stop, after which the process publishes
  nothing) or ``running`` (sent at most every ``period`` seconds while the counts change);
* ``values``: ``run_id``, then one ``KeyValue`` per topic: key = topic name, value =
  ``<count> <first publish time, ns since the epoch>``, and per topic of the process's
  publishers key ``matched <topic>``, value = the fewest subscriptions one of them has
  matched (the launch's start gate waits until that is every subscription in the graph:
  a writer that has not matched the recorder's reader sends it nothing), and per RPC
  request topic key ``clients <topic>``, value = the request-id uuids of the process's
  RPC clients on it (:mod:`cst_ros.ros.rpc`), so that a bag check can tell the run's
  requests from those of a client outside the run.

Counted is every publish through a :class:`CountedPublisher`: the publishers of
:meth:`cst_ros.ros.node.CstNode.publish_on` and of the RPC helpers (:mod:`cst_ros.ros.rpc`)
are made by :func:`counted`; rclpy itself is left as it is.  Not counted: ``/cst_ros/sent``
itself, ``/rosout`` (written by rcl, not by a Python publisher), ``/parameter_events``
(per-node bookkeeping sent while a node is still being discovered) and service
introspection events (rcl).  A publisher made with plain ``create_publisher`` is not
counted, and a bag check then finds more recorded than sent on its topic.
"""

from __future__ import annotations

import os
import threading
import time
import weakref
from typing import Any

from cst_ros.ros.messages import SENT, encode_diagnostics
from cst_ros.ros.shutdown import FINAL_ACK_S

_lock = threading.Lock()
_counts: dict[str, list] = {}  # topic -> [count, first publish ns]
_publishers: weakref.WeakSet = weakref.WeakSet()  # the rclpy publishers behind the counted
_clients: dict[str, set] = {}  # request topic -> uuids of this process's RPC clients


class CountedPublisher:
    """An rclpy publisher whose ``publish`` is counted; everything else is the publisher's
    (``topic_name``, ``get_subscription_count``, ...).  ``publisher``: the rclpy one."""

    __slots__ = ("publisher", "topic_name")

    def __init__(self, publisher: Any):
        self.publisher = publisher
        self.topic_name = publisher.topic_name  # resolved once: the key of its counts

    def publish(self, msg: Any) -> None:
        """Publish ``msg``; counted only once it was handed to the middleware."""
        self.publisher.publish(msg)
        with _lock:
            entry = _counts.get(self.topic_name)
            if entry is None:
                _counts[self.topic_name] = [1, time.time_ns()]
            else:
                entry[0] += 1

    def __getattr__(self, name: str) -> Any:
        return getattr(self.publisher, name)


def counted(publisher: Any) -> CountedPublisher:
    """``publisher`` (rclpy) with its publishes counted, and its matched subscriptions and
    acknowledgements part of this process's reports."""
    _publishers.add(publisher)
    return CountedPublisher(publisher)


def counts() -> dict[str, tuple[int, int]]:
    """topic -> (messages sent, first publish time [ns]) so far."""
    with _lock:
        return {t: (c, first) for t, (c, first) in _counts.items()}


def note_client(request_topic: str, client_uuid: str) -> None:
    """Report ``client_uuid`` (an RPC client's request-id uuid) as this process's."""
    with _lock:
        _clients.setdefault(request_topic, set()).add(client_uuid)


def clients() -> dict[str, str]:
    """request topic -> this process's RPC client uuids on it, space-separated, sorted."""
    with _lock:
        return {t: " ".join(sorted(u)) for t, u in _clients.items()}


def matched() -> dict[str, int]:
    """topic -> the fewest subscriptions matched by one of this process's publishers."""
    out: dict[str, int] = {}
    for publisher in list(_publishers):
        try:
            topic, n = publisher.topic_name, publisher.get_subscription_count()
        except Exception:  # noqa: BLE001 - destroyed meanwhile: no longer ours to report
            continue
        out[topic] = min(n, out.get(topic, n))
    return out


class SentReporter:
    """Publishes this process's counts on ``/cst_ros/sent`` (latched, one per process)."""

    def __init__(self, node: Any, period: float = 0.25, run_id: str | None = None):
        self.node = node
        if run_id is None:
            run_id = node.get_parameter("run_id").value if node.has_parameter("run_id") else ""
        self.run_id = str(run_id)
        # latched(100): keep-last 1 would replace a report the recorder has not acknowledged
        # yet, which the recorder counts as a lost message; 100 covers any backlog here.
        # Not counted: the counts do not count themselves
        self._pub = node.create_publisher(SENT.msg_type, SENT.name, SENT.profile())
        self._last = None
        self._final = False
        self._timer = node.create_timer(period, self.publish)

    def message(self, final: bool = False) -> Any:
        values = {"run_id": self.run_id}
        values.update((t, f"{c} {first}") for t, (c, first) in sorted(counts().items()))
        values.update((f"matched {t}", str(n)) for t, n in sorted(matched().items()))
        values.update((f"clients {t}", u) for t, u in sorted(clients().items()))
        return encode_diagnostics(
            self.node.get_fully_qualified_name(),
            "final" if final else "running",
            values,
            stamp=self.node.get_clock().now().to_msg(),
            hardware_id=f"pid {os.getpid()}",
        )

    def publish(self) -> None:
        """Publish the counts if they changed since the last report."""
        if self._final:
            return
        now = (counts(), matched(), clients())
        if now == self._last:
            return
        self._last = now
        self._pub.publish(self.message())

    def final(self, timeout: float = FINAL_ACK_S) -> bool:
        """Publish the final counts and wait until every subscriber (the recorder) has
        acknowledged them and everything else this process's publishers sent; False if
        that took longer than ``timeout`` seconds in all (a dead reader never acks).

        Without the wait, the last messages (an FVI node's last progress report) can
        still be in the writer's queue when the process exits: measured once, 1 of 2
        progress messages missing from a bag.  The wait must outlast one repair round:
        a sample lost on the wire is resent only after the writer's next heartbeat,
        3 s apart in Fast DDS (with 2 s, 2 of 20 soak runs ended without a simulator's
        final report although every message was in the bag)."""
        from rclpy.duration import Duration

        self._final = True
        self._timer.cancel()
        self._pub.publish(self.message(final=True))
        deadline = time.monotonic() + timeout
        acked = True
        for publisher in [self._pub] + [p for p in list(_publishers) if p is not self._pub]:
            left = deadline - time.monotonic()
            try:
                acked = publisher.wait_for_all_acked(Duration(seconds=max(0.0, left))) and acked
            except Exception:  # noqa: BLE001 - destroyed meanwhile: nothing left to deliver
                continue
        return acked
