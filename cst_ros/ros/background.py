"""A node spun by a thread of its own, in a private context (monitors, probes, tools)."""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, ShutdownException, SingleThreadedExecutor

from cst_ros.ros.node import CstNode


class BackgroundNode:
    """A :class:`~cst_ros.ros.node.CstNode` (``node``) in its own context, spun by a daemon
    thread until ``close()``.

    Parameters
    ----------
    name : str
        The node's name.
    domain_id : int, optional
        Default: ``ROS_DOMAIN_ID`` of the environment.
    on_error : callable, optional
        Called (in the spin thread) with the exception of a callback that raised, after
        its log line: e.g. the launch monitor ends the launch with it instead of waiting
        for a result that the failed callback would have delivered.

    A callback that raises never ends the spinning silently: the exception is kept in
    ``error`` (the first one) and reported on stderr as one line each time, and the
    thread keeps spinning.
    """

    def __init__(
        self,
        name: str,
        domain_id: int | None = None,
        on_error: Callable[[BaseException], None] | None = None,
    ):
        self.name = name
        self.error: BaseException | None = None
        self.on_error = on_error
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context, domain_id=domain_id)
        try:
            self.node = CstNode(name, context=self.context, start_parameter_services=False)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except Exception:
            self.context.try_shutdown()
            raise  # not swallowed: the caller gets it, with the context closed
        self._closing = False
        self.thread = threading.Thread(target=self._spin, daemon=True, name=f"spin-{name}")
        self.thread.start()

    def _spin(self) -> None:
        while not self._closing and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except (ExternalShutdownException, ShutdownException):
                return  # the context was shut down: nothing left to spin
            except Exception as exc:  # noqa: BLE001 - reported, not swallowed
                if self._closing or not self.context.ok():
                    return  # the context was shut down under the spin: expected in close()
                self._report(exc)

    def _report(self, exc: BaseException) -> None:
        if self.error is None:
            self.error = exc
        print(
            f"{self.name}: a callback failed: {type(exc).__name__}: {exc}",
            file=sys.stderr,
            flush=True,
        )
        if self.on_error is not None:
            try:
                self.on_error(exc)
            except Exception as hook_exc:  # noqa: BLE001 - the spin thread must go on
                print(
                    f"{self.name}: its error handler failed too: "
                    f"{type(hook_exc).__name__}: {hook_exc}",
                    file=sys.stderr,
                    flush=True,
                )

    def close(self) -> None:
        """Stop the spin thread first, then the context (the thread never waits on a
        dead context, which would abort the process). Idempotent."""
        if self._closing:
            return
        self._closing = True
        self.thread.join(timeout=2)
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()
