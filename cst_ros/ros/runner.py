"""What ``ros2 run cst_ros <node> [--ros-args ...]`` does, without ros2cli.

A node module's entry point is just::

    def main(argv=None):
        sys.exit(run_node(MapperNode, argv))

All ``--ros-args`` (``-r __ns:=/target``, ``-r __node:=name``,
``--params-file config/x.yaml``, ``-p key:=value``, ``--log-level``) are
handled by rcl through ``rclpy.init(args=argv)``; the node sees them as the
global arguments of the default context.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Callable, Optional, Sequence

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, \
    SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node


#: Set by :class:`cst_ros.ros.launcher.Launcher` in each node's environment.
LAUNCHER_PID_ENV = 'CST_ROS_LAUNCHER_PID'


def _exit_with_launcher() -> None:
    # Node processes run in their own session, so a launcher that dies
    # without stopping them (SIGKILL, crash) would leave them orphaned: ask
    # Linux to send SIGTERM (a clean rclpy shutdown) when the parent dies.
    # Popped so that processes this node starts do not inherit it.
    launcher = os.environ.pop(LAUNCHER_PID_ENV, None)
    if not launcher or not sys.platform.startswith('linux'):
        return
    import ctypes
    pr_set_pdeathsig = 1
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0) != 0:
        return
    if os.getppid() != int(launcher):  # died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


def run_node(node_factory: Callable[[], Node], argv: Optional[Sequence[str]] = None,
             *, multi_threaded: bool = False, num_threads: Optional[int] = None) -> int:
    """Initialize rclpy with ``argv``, spin the node, shut down cleanly.

    Parameters
    ----------
    node_factory : callable
        Returns the node (typically the node class itself). It runs after
        ``rclpy.init``, so it can read remaps and parameter overrides.
    argv : sequence of str, optional
        Full command line including the program name; default ``sys.argv``.
    multi_threaded : bool
        ``SingleThreadedExecutor`` (default) or ``MultiThreadedExecutor``.
        rclpy 7.1's multi-threaded executor can delay ready callbacks by
        0.1-1 s under load (ros2/rclpy#1452, measured here: single-state RPC
        p99 360-400 ms under load against ~5 ms single-threaded), and every
        cst_ros node serves RPCs; long work runs in the nodes' own threads.
    num_threads : int, optional
        Threads of the ``MultiThreadedExecutor`` (default: rclpy's choice).

    Returns
    -------
    int
        Exit code: 0 after SIGINT/SIGTERM or a normal end, 1 if the node
        could not be created because of a bad parameter or argument (one log
        line, no traceback). Other exceptions propagate.
    """
    argv = list(sys.argv if argv is None else argv)
    _exit_with_launcher()
    # rclpy's signal handlers (installed by init for the default context)
    # shut the context down on SIGINT and SIGTERM; that wakes the executor,
    # whose spin() then returns or raises ExternalShutdownException.
    rclpy.init(args=argv)
    node = None
    executor = None
    try:
        try:
            node = node_factory()
        except (ValueError, ParameterException) as exc:
            if not rclpy.ok():
                return 0  # interrupted while starting
            name = argv[0].rsplit('/', 1)[-1] if argv else 'node'
            get_logger(name).fatal(f'cannot start: {exc}')
            return 1
        executor = MultiThreadedExecutor(num_threads=num_threads) if multi_threaded \
            else SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass  # a signal arrived outside spin() or rclpy re-raised it
    except Exception:
        if rclpy.ok():
            raise
        # Shutdown raced with node start-up (entities on a dead context):
        # that is an interrupted start, not a crash.
    finally:
        if executor is not None:
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
