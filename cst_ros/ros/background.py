"""A node spun by a thread of its own, in a private context (monitors, probes, tools)."""
import threading

import rclpy
from rclpy.executors import SingleThreadedExecutor


class BackgroundNode:
    """``rclpy`` node in its own context, spun by a daemon thread until ``close()``.

    Parameters
    ----------
    name : str
    domain_id : int, optional. Default: ``ROS_DOMAIN_ID`` of the environment.
    """

    def __init__(self, name, domain_id=None):
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context, start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True, name=f"spin-{name}")
        self.thread.start()

    def _spin(self):
        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.1)
        except Exception:  # noqa: BLE001 - the context was shut down under the spin
            pass

    def close(self):
        self.context.try_shutdown()
        self.thread.join(timeout=2)
