"""A node spun by a thread of its own, in a private context (monitors, probes, tools)."""

import sys
import threading

import rclpy
from rclpy.executors import ExternalShutdownException, ShutdownException, SingleThreadedExecutor


class BackgroundNode:
    """``rclpy`` node in its own context, spun by a daemon thread until ``close()``.

    Parameters
    ----------
    name : str
    domain_id : int, optional. Default: ``ROS_DOMAIN_ID`` of the environment.

    A callback that raises does not end the spinning silently: the exception is kept in
    ``error`` and reported on stderr as one line, and the thread keeps spinning.
    """

    def __init__(self, name, domain_id=None):
        self.name = name
        self.error = None
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context, domain_id=domain_id)
        try:
            self.node = rclpy.create_node(
                name, context=self.context, start_parameter_services=False
            )
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except Exception:
            self.context.try_shutdown()
            raise
        self._closing = False
        self.thread = threading.Thread(target=self._spin, daemon=True, name=f"spin-{name}")
        self.thread.start()

    def _spin(self):
        while not self._closing and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except (ExternalShutdownException, ShutdownException):
                return
            except Exception as exc:  # noqa: BLE001 - reported, not swallowed
                if self._closing or not self.context.ok():
                    return  # the context was shut down under the spin: expected in close()
                self.error = exc
                print(
                    f"{self.name}: a callback failed: {type(exc).__name__}: {exc}",
                    file=sys.stderr,
                    flush=True,
                )

    def close(self):
        """Stop the spin thread first, then the context (the thread never waits on a
        dead context, which would abort the process). Idempotent."""
        if self._closing:
            return
        self._closing = True
        self.thread.join(timeout=2)
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()
