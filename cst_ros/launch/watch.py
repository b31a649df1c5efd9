"""What the launch's own ROS nodes share: the lead's monitor (:mod:`cst_ros.launch.monitor`)
and a joined host's node (:mod:`cst_ros.launch.hosts`) watch the graph, subscribe with a
callback whose failure names its topic, and report their final sent counts the same way."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING

from cst_ros.launch.graph import node_name
from cst_ros.ros import messages as wire
from cst_ros.ros.network import ANNOUNCEMENT_SECONDS

if TYPE_CHECKING:
    from rclpy.node import Node

    from cst_ros.ros.background import BackgroundNode
    from cst_ros.ros.node import CstNode
    from cst_ros.ros.sent import SentReporter


class MonitorError(RuntimeError):
    """A monitor callback could not handle a message (names the topic)."""


class GraphWatch:
    """Which of some nodes have left the ROS graph, looked up at most once per ``every`` s
    (called from a wait's predicate, which runs every 0.1 s).

    Nodes that stopped together (a frozen host) leave one by one, as each participant's
    lease ends: within one announcement period of each other. The first departure is
    therefore looked at again ``settle`` s later, and only then reported, with all that
    left by then (a test saw a frozen host's /mapper and /transfer named without its two
    simulators, which left a moment later).
    """

    def __init__(self, node: Node, every: float = 1.0, settle: float = ANNOUNCEMENT_SECONDS):
        self.node, self.every, self.settle, self.checked = node, every, settle, 0.0
        self.first_gone = None  # when a departure was first seen

    def gone(self, names: Iterable[str]) -> list[str]:
        now = time.monotonic()
        if not names:
            return []
        if self.first_gone is not None:
            if now < self.first_gone + self.settle:
                return []
        elif now < self.checked + self.every:
            return []
        self.checked = now
        present = {node_name(ns, name) for name, ns in self.node.get_node_names_and_namespaces()}
        gone = [n for n in names if n not in present]
        if gone and self.first_gone is None:
            self.first_gone = now
            return []
        self.first_gone = None
        return gone


def report_final_and_close(
    background: BackgroundNode, reporter: SentReporter | None, prompt: bool
) -> None:
    """Publish a launch node's final counts (the short wait after a death), then close it."""
    from cst_ros.ros import shutdown

    try:
        if reporter is not None and background.context.ok():
            reporter.final(shutdown.PROMPT_ACK_S if prompt else shutdown.FINAL_ACK_S)
    finally:
        background.close()


def subscribe(
    node: CstNode, topic: wire.Topic, callback: Callable, name: str | None = None
) -> None:
    """Subscribe ``callback`` to ``topic`` (its type and QoS) under ``name`` (default: its
    own); a failure of the callback names the topic (BackgroundNode logs and reports it)."""
    name = name or topic.name

    def run(msg):
        try:
            callback(msg)
        except Exception as exc:
            raise MonitorError(
                f"{name}: cannot handle a message: {type(exc).__name__}: {exc}"
            ) from exc

    node.subscribe(topic, run, name, guarded=False)  # a failure ends the launch, not one line
