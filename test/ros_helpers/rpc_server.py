"""RPC server node for the tests, run as its own process through run_node.

Reply per row: ``[gain * x..., sum(x)]``, shape (n, dim + 1). Sentinel
inputs exercise the failure paths: ``x[0, 0] == -999`` makes the handler
raise RuntimeError, ``x[0, 0] == -777`` makes it return NaN, ``x[0, 0] == -555``
makes it sleep ``x[0, 1]`` seconds (a slow handler, to fill the request queue).
"""

import sys
import time
from dataclasses import dataclass

import numpy as np

from cst_ros.core._validation import as_batch
from cst_ros.core.config import Section, setting
from cst_ros.ros.node import CstNode
from cst_ros.ros.params import declare_section
from cst_ros.ros.rpc import ArrayRpcServer
from cst_ros.ros.runner import run_node


@dataclass(frozen=True)
class Specs(Section):
    dim: int = setting(4, "state dimension", range=(1, 64), read_only=False)
    gain: float = setting(2.0, "output gain", range=(0.0, 10.0), read_only=False)
    mode: str = setting("normal", "test mode", choices=("normal", "strict"), read_only=False)
    label: str = setting("fixed", "cannot change at run time")


class RpcTestServer(CstNode):
    def __init__(self):
        super().__init__("rpc_test_server")
        declare_section(self, Specs)
        self.server = ArrayRpcServer(self, "query", "reply", self.on_states)
        self.get_logger().info(f"serving {self.server.request_topic} -> {self.server.reply_topic}")

    def on_states(self, states: np.ndarray) -> np.ndarray:
        x = as_batch("states", states, self.get_parameter("dim").value)
        if x[0, 0] == -999:
            raise RuntimeError("simulated handler bug")
        if x[0, 0] == -555:
            time.sleep(x[0, 1])
        if x[0, 0] == -777:
            return np.full((x.shape[0], x.shape[1] + 1), np.nan)
        gain = self.get_parameter("gain").value
        return np.hstack([gain * x, x.sum(axis=1, keepdims=True)])


if __name__ == "__main__":
    # Single-threaded: rclpy 7.1's MultiThreadedExecutor delays requests by up
    # to ~1 s under concurrent load (ros2/rclpy#1452), which would make the
    # test slow and timing-sensitive. Pass --multi-threaded to use it anyway.
    multi = "--multi-threaded" in sys.argv
    argv = [a for a in sys.argv if a != "--multi-threaded"]
    sys.exit(run_node(RpcTestServer, argv, multi_threaded=multi))
