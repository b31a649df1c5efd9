"""SIGINT/SIGTERM before ``run_node`` has set up its own handlers: remembered, not raised.

A node process spends its first second or more importing numpy, scipy and rclpy; a
launcher that stops the graph in that window (Ctrl-C right after the start) used to get a
KeyboardInterrupt traceback from the middle of an import. ``cst_ros/nodes/__init__.py``
imports this module first; it installs the handlers only in a ROS node process (one
started with ``--ros-args``, as every launcher does), never in a program that merely
imports the nodes (tests, the CLI).
"""

import signal
import sys
import threading

received = None  # the first signal number, once one arrived


def _remember(signum, _frame):
    global received
    if received is None:
        received = signum


if "--ros-args" in sys.argv and threading.current_thread() is threading.main_thread():
    for _sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(_sig, _remember)
