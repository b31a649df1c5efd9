"""A node whose teardown hangs in C with the GIL held, run as its own process through
run_node: what Fast DDS 2.14's busy-wait in the participant's deletion
(eProsima/Fast-DDS#6513) looks like to Python. ``--before`` hangs before the work is
done instead (in the final counts' report): that one is a bug, and faulthandler's stacks
and exit code 1 say so."""

import ctypes
import sys

from cst_ros.ros import sent
from cst_ros.ros.node import CstNode
from cst_ros.ros.runner import run_node

BEFORE = "--before" in sys.argv


def _hang():
    ctypes.PyDLL(None).sleep(60)  # PyDLL: the call keeps the GIL


class HungTeardown(CstNode):
    def __init__(self):
        super().__init__("hung_teardown")
        self.get_logger().info("up")

    def destroy_node(self):
        _hang()
        return super().destroy_node()


if BEFORE:
    sent.SentReporter.final = lambda self, timeout: _hang()

if __name__ == "__main__":
    sys.exit(run_node(HungTeardown, [a for a in sys.argv if a != "--before"]))
