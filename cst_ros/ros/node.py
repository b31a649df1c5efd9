"""What a cst_ros node is: an rclpy node on the topic table, its publishing counted.

Every node of the graph, the bag recorder and player, the RPC helpers' hidden nodes and
:class:`cst_ros.ros.background.BackgroundNode` are a :class:`CstNode`::

    class MapperNode(CstNode):
        def __init__(self):
            super().__init__("mapper")
            self.chi_pub = self.publish_on(CHI)              # counted for /cst_ros/sent
            self.subscribe(CHI, self._on_chi)                # validated, failures logged
            self.trigger(LEARN, self._learn_srv)             # std_srvs/Trigger, introspected
            self.diagnostics = self.diagnostics_on(CHI_DIAGNOSTICS, "cst_ros/mapper/chi")

A topic's name, type and QoS come from its entry in :mod:`cst_ros.ros.messages`; what a
publisher returned by :meth:`CstNode.publish_on` sends is counted (:mod:`cst_ros.ros.sent`),
and rclpy itself is never patched.
"""

from __future__ import annotations

import json
import traceback
from collections.abc import Callable, Mapping
from typing import Any

from rclpy.node import Node

from cst_ros.ros import messages, sent
from cst_ros.ros.params import ParameterGuard
from cst_ros.ros.throttle import ThrottledLog


class Diagnostics:
    """One diagnostic status, latched on a topic of the table and also sent on /diagnostics
    (:meth:`CstNode.diagnostics_on`)."""

    def __init__(self, node: CstNode, topic: messages.Topic, name: str):
        self.node, self.name = node, name
        self.latched = node.publish_on(topic)
        self.aggregate = node.publish_on(messages.DIAGNOSTICS)

    def publish(self, message: str, values: Mapping[str, Any], error: bool = False) -> None:
        """An OK status with ``values`` (dict) as key/value strings; ``error``: an ERROR
        status, the stage failed (``message`` says why and how to retry)."""
        if self.node.has_parameter("run_id"):
            values = {**values, "run_id": self.node.get_parameter("run_id").value}
        arr = messages.encode_diagnostics(
            self.name, message, values, stamp=self.node.get_clock().now().to_msg(), error=error
        )
        self.latched.publish(arr)
        self.aggregate.publish(arr)


class CstNode(Node):
    """An rclpy ``Node`` that publishes, subscribes and serves by the topic table.

    ``parameter_guard``: the checks of the config sections declared on this node
    (:func:`cst_ros.ros.params.declare_section`). Other arguments as ``rclpy.node.Node``.
    """

    def __init__(self, node_name: str, **kwargs: Any):
        super().__init__(node_name, **kwargs)
        self.parameter_guard = ParameterGuard(self)
        # one throttled log line per input and period (cst_ros.ros.throttle)
        self._input_log = ThrottledLog(self.get_logger())

    # -- out ------------------------------------------------------------------------------
    def publish_on(
        self, topic: messages.Topic, name: str | None = None, depth: int | None = None
    ) -> sent.CountedPublisher:
        """A counted publisher of ``topic`` (under ``name`` instead of the table's, e.g. a
        resolved one; ``depth`` for a ``latched(depth)`` topic)."""
        return self.counted_publisher(
            topic.msg_type, topic.name if name is None else name, topic.profile(depth)
        )

    def counted_publisher(
        self, msg_type: type, name: str, qos: Any, **kwargs: Any
    ) -> sent.CountedPublisher:
        """``create_publisher(msg_type, name, qos, **kwargs)``, counted: for the topics
        that are not in the table (the RPC pairs, a bag's)."""
        return sent.counted(self.create_publisher(msg_type, name, qos, **kwargs))

    def diagnostics_on(self, topic: messages.Topic, name: str) -> Diagnostics:
        """The diagnostic status ``name``, latched on ``topic`` and sent on /diagnostics."""
        return Diagnostics(self, topic, name)

    # -- in -------------------------------------------------------------------------------
    def subscribe(
        self,
        topic: messages.Topic,
        callback: Callable[[Any], None],
        name: str | None = None,
        *,
        guarded: bool = True,
    ) -> Any:
        """Subscribe to ``topic`` (under ``name`` instead of the table's) with the
        subscriber's QoS; the callback runs behind :meth:`guarded` (``guarded=False``: as
        it is, for a callback that handles its own failures)."""
        name = topic.name if name is None else name
        cb = self.guarded(name, callback) if guarded else callback
        return self.create_subscription(topic.msg_type, name, cb, topic.profile(subscriber=True))

    def guarded(self, what: str, callback: Callable[[Any], None]) -> Callable[[Any], None]:
        """``callback(msg)`` behind the node's last line of defence.

        Callbacks validate explicitly and raise ``ValueError`` with a reason; that becomes
        one log line per ``what`` and period (cst_ros.ros.throttle). Any other exception is
        a bug, logged with its traceback the same way: the executor would otherwise stop
        the node (run_node lets callback exceptions propagate).
        """
        log = self._input_log

        def cb(msg):
            try:
                callback(msg)
            except ValueError as exc:
                log.error(what, f"{what}: rejected: {exc}")
            except Exception:  # noqa: BLE001 - last line of defence, see the docstring
                log.error(
                    what + "#bug",
                    f"{what}: unexpected error, message ignored:\n"
                    f"{traceback.format_exc().rstrip()}",
                )

        return cb

    # -- std_srvs/Trigger ---------------------------------------------------------------------
    def trigger(self, service: messages.TriggerService, callback: Callable) -> Any:
        """Serve ``service`` with ``callback(request, response) -> response``; its calls are
        published on ``<service>/_service_event`` with their contents (rcl introspection,
        rclpy >= 4 / Jazzy): a bag then shows who asked for what and when."""
        from rclpy.service_introspection import ServiceIntrospectionState

        srv = self.create_service(service.msg_type, service.name, callback)
        srv.configure_introspection(
            self.get_clock(),
            messages.SERVICE_EVENT.profile(),
            ServiceIntrospectionState.CONTENTS,
        )
        return srv

    def trigger_reply(self, what: str, action: Callable[[], dict], resp: Any) -> Any:
        """Fill a std_srvs/Trigger response from ``action()`` (a dict, sent as JSON); a
        failure is a reply with the reason and a log line, never a crash of the node."""
        try:
            resp.message = json.dumps(action())
            resp.success = True
        except Exception as exc:  # noqa: BLE001 - any failure becomes the reply's reason
            self.get_logger().warning(f"{what}: {exc}")
            resp.success, resp.message = False, str(exc)
        return resp
