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

import contextlib
import faulthandler
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import (
    Executor,
    ExternalShutdownException,
    MultiThreadedExecutor,
    SingleThreadedExecutor,
)
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from cst_ros.ros import sent
from cst_ros.ros.early_signals import stop_on_signals
from cst_ros.ros.shutdown import (
    FINAL_ACK_S,
    HARD_LIMIT_S,
    PROMPT_ACK_S,
    SPIN_PERIOD_S,
    WATCHDOG_S,
)
from cst_ros.ros.usage import help_requested, node_help, node_options

#: Set by :class:`cst_ros.ros.supervisor.Supervisor` in each process's environment.
SUPERVISOR_PID_ENV = "CST_ROS_SUPERVISOR_PID"


def _exit_with_supervisor() -> None:
    # Node processes run in their own process group, so a supervisor that dies without
    # stopping them (SIGKILL, crash) would leave them orphaned: ask Linux to send SIGTERM (a clean
    # rclpy shutdown) when the parent dies. Popped so that processes this node starts do
    # not inherit it.
    supervisor = os.environ.pop(SUPERVISOR_PID_ENV, None)
    if not supervisor or not sys.platform.startswith("linux"):
        return
    supervisor = int(supervisor)
    if os.getppid() != supervisor:
        # started by a child of the supervisor (`ros2 launch` under a test, a shell): its
        # parent watches it; but if the supervisor is gone already, leave with it
        if not _pid_exists(supervisor):
            os.kill(os.getpid(), signal.SIGTERM)
        return
    import ctypes

    pr_set_pdeathsig = 1
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0) != 0:
        return
    if os.getppid() != supervisor:  # died before prctl took effect
        os.kill(os.getpid(), signal.SIGTERM)


def _pid_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process: it exists
    return True


def run_node(
    node_factory: Callable[[], Node],
    argv: Sequence[str] | None = None,
    *,
    multi_threaded: bool = False,
    num_threads: int | None = None,
) -> int:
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

    Notes
    -----
    SIGINT and SIGTERM both stop the node in order; the final ``/cst_ros/sent`` counts
    wait up to ``shutdown.FINAL_ACK_S`` (3.5 s) for the subscribers' acknowledgements
    after SIGINT, up to ``shutdown.PROMPT_ACK_S`` (0.5 s) after SIGTERM; the whole stop
    stays under the SIGINT grace of whoever stopped the node (:mod:`cst_ros.ros.shutdown`).

    Returns
    -------
    int
        Exit code: 0 after SIGINT/SIGTERM or a normal end, 1 if rclpy could
        not be initialized (e.g. a missing or broken ``--params-file``) or the
        node could not be created because of a bad parameter or argument (one
        line, no traceback). Other exceptions propagate.
    """
    argv = list(sys.argv if argv is None else argv)
    name = argv[0].rsplit("/", 1)[-1].removesuffix(".py") if argv else "node"
    if help_requested(argv):  # the usage, and nothing started
        module = sys.modules.get(getattr(node_factory, "__module__", ""))
        print(node_help(name, module.__doc__ if module else None, node_options(node_factory)))
        return 0
    _exit_with_supervisor()
    # The first signal only ends the spin loop; the shutdown below is ordered. The handlers
    # stay until the process leaves: a second signal (`ros2 launch` SIGINTs its nodes itself
    # on top of the terminal's Ctrl-C to the group) must not raise KeyboardInterrupt in the
    # middle of the shutdown or the interpreter's exit (measured: exit code -2).
    with stop_on_signals() as stop:
        code = _run(node_factory, argv, name, stop, multi_threaded, num_threads)
        if stop.is_set() and code == 0:
            # Everything is closed; the interpreter's own teardown (module by module, numpy,
            # scipy) only adds seconds under load, long enough for `ros2 launch` to escalate
            # to SIGTERM, which then kills the half-finalized process (measured: exit -15).
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)
    return code


def _run(
    node_factory: Callable[[], Node],
    argv: list[str],
    name: str,
    stop: threading.Event,
    multi_threaded: bool,
    num_threads: int | None,
) -> int:
    node = None
    executor = None
    reporter = None
    try:
        problem = _params_file_problem(argv)
        if problem:  # checked first: rcl would log a line of its own before failing
            print(f"{name}: cannot start: {problem}", file=sys.stderr, flush=True)
            return 1
        try:
            rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
        except Exception as exc:  # noqa: BLE001 - rcl's argument/params-file errors
            print(f"{name}: cannot start: {_one_line(exc)}", file=sys.stderr, flush=True)
            return 1
        if stop.is_set():
            return 0
        try:
            node = node_factory()
        except (ValueError, ParameterException) as exc:
            if stop.is_set():
                return 0  # interrupted while starting
            get_logger(name).fatal(f"cannot start: {exc}")
            return 1
        reporter = sent.SentReporter(node)
        executor = (
            MultiThreadedExecutor(num_threads=num_threads)
            if multi_threaded
            else SingleThreadedExecutor()
        )
        executor.add_node(node)
        spin_until_stopped(executor, stop, SPIN_PERIOD_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass  # a signal arrived outside spin() or rclpy re-raised it: a stop, not an error
    finally:
        _shutdown(node, executor, reporter, prompt=stop.signum == signal.SIGTERM)
    return 0


def spin_until_stopped(
    executor: Executor,
    stop: threading.Event,
    period: float,
    until: Callable[[], bool] | None = None,
) -> None:
    """Spin ``executor`` until ``stop`` is set, the context shuts down or ``until()`` holds.

    The wait is bounded (``period`` seconds): Python runs a signal handler only between
    two waits.
    """
    while not stop.is_set() and rclpy.ok() and not (until is not None and until()):
        executor.spin_once(timeout_sec=period)


@contextlib.contextmanager
def ros_session(argv: Sequence[str]) -> Iterator[threading.Event]:
    """``rclpy.init(argv)`` under :func:`stop_on_signals` (yields its stop event);
    ``rclpy.try_shutdown()`` and the previous signal handlers on exit.

    For the processes that are no ``run_node`` node (the recorder, the player): they
    close their node inside the block, then this closes the context.
    """
    # a recorder whose launch died (kill -9) must not record on forever: SIGTERM, as the
    # nodes get it (measured: two orphaned recorders still running 74 min later)
    _exit_with_supervisor()
    # the same one-line fatal errors as run_node's (SystemExit: message on stderr, code 1)
    name = os.path.basename(argv[0]) if argv else "cst_ros"
    problem = _params_file_problem(argv)
    if problem:
        raise SystemExit(f"{name}: cannot start: {problem}")
    with stop_on_signals() as stop:
        try:
            rclpy.init(args=list(argv), signal_handler_options=SignalHandlerOptions.NO)
        except Exception as exc:  # noqa: BLE001 - rcl's argument/params-file errors
            raise SystemExit(f"{name}: cannot start: {_one_line(exc)}") from None
        try:
            yield stop
        finally:
            rclpy.try_shutdown()
            if _teardown_limit is not None:
                _teardown_limit.cancel()


_teardown_limit = None  # what limit_teardown() armed


def limit_teardown() -> None:
    """Bound what is left of a :func:`ros_session` process's stop (its node's and the
    context's destruction) by the run_node nodes' hard limit.

    Call it once the work is saved (the recorder: after its bag is finished). Fast DDS's
    participant deletion can busy-wait with the GIL held (see :func:`_shutdown`); with no
    supervisor left to SIGKILL it (the launch killed -9), a recorder hung there for good
    (a fresh-clone run: still alive 10 s after the launch died).
    """
    global _teardown_limit
    if _teardown_limit is None:
        name = os.path.basename(sys.argv[0]) if sys.argv else "cst_ros"
        _teardown_limit = _TeardownLimit(time.monotonic() + HARD_LIMIT_S, name)
        _teardown_limit.begin()


def _shutdown(node, executor, reporter, prompt=False) -> None:
    # Order matters: queries still in flight are parked first (a worker thread must not
    # see "client closed" and report the run as failed), the final counts are handed to
    # the recorder, then the RPC clients' threads stop (destroy_node) before the context.
    # After SIGTERM (``prompt``) the wait for acknowledgements is short: the supervisor
    # sends it first when a process of the run has died, whose readers never acknowledge,
    # and the full wait then only delays the end (measured: 3.5 s of a 8.4 s exit).
    from cst_ros.ros import rpc

    rpc.begin_shutdown()
    threading.excepthook = _quiet_excepthook
    # a stop that hangs (seen once in a real `ros2 launch`: a node still there 15 s after
    # SIGINT, then SIGKILLed) must not outlive the SIGINT grace (shutdown.SIGINT_GRACE_S)
    watchdog = threading.Timer(WATCHDOG_S, _leave_stuck_shutdown)
    watchdog.daemon = True
    watchdog.start()
    # That timer needs the GIL, and the hang that was seen holds it: destroying the last
    # node deletes the DDS participant, and Fast DDS 2.14 (DomainParticipantImpl::
    # set_listener, eProsima/Fast-DDS#6513) then busy-waits, holding the lock that a
    # discovery callback of a departing peer needs to finish, for as long as the callback
    # is starved: measured 100 % CPU in destroy_node (rcl_node_fini -> destroy_participant)
    # until SIGKILL, 1 in ~60 stops of the graph. So the hard limit is a C timer:
    # faulthandler's until the work is done, then one that leaves with code 0 (a node that
    # finished its work has not failed, and `ros2 launch` said "process has died").
    limit = _TeardownLimit(time.monotonic() + HARD_LIMIT_S, _node_name(node))
    if reporter is not None and rclpy.ok():
        try:
            reporter.final(PROMPT_ACK_S if prompt else FINAL_ACK_S)
        except Exception as exc:  # noqa: BLE001 - the counts are a report, not the job
            print(
                f"could not publish the final sent counts: {_one_line(exc)}",
                file=sys.stderr,
                flush=True,
            )
    if executor is not None:
        executor.shutdown(timeout_sec=1.0)
    limit.begin()  # the work is done: from here a hang of the teardown ends with code 0
    if node is not None:
        node.destroy_node()
    rclpy.try_shutdown()
    watchdog.cancel()
    limit.cancel()


def _node_name(node) -> str:
    try:
        return node.get_fully_qualified_name() if node is not None else "node"
    except Exception:  # noqa: BLE001 - only a name for a line
        return "node"


class _TeardownLimit:
    """The hard limit of a stop, ``deadline`` on the monotonic clock.

    Until :meth:`begin`, faulthandler's C timer: a stop stuck in C with the GIL held
    before the work is done is a bug, and its stacks say where. From :meth:`begin` on (the
    final counts are acknowledged, or the bag is finished), the DDS teardown is all that is
    left, and its known hang (Fast DDS 2.14, eProsima/Fast-DDS#6513) is no failure of the
    node: a C timer of :mod:`cst_ros.ros.exit_timer` says so in one line and leaves with
    code 0. Where there is no such timer, faulthandler stays."""

    def __init__(self, deadline: float, name: str):
        self.deadline, self.name = deadline, name
        self.faulthandler = _arm_hard_limit(max(deadline - time.monotonic(), 0.1))
        self.exit_timer = None

    def begin(self) -> None:
        from cst_ros.ros import exit_timer

        left = max(self.deadline - time.monotonic(), 0.1)
        self.exit_timer = exit_timer.arm(
            left,
            f"{self.name}: the DDS teardown did not end within {HARD_LIMIT_S:g} s of the stop "
            f"(Fast DDS 2.14's participant deletion, eProsima/Fast-DDS#6513); the work was "
            f"done: leaving with exit code 0",
        )
        if self.exit_timer is not None and self.faulthandler:
            faulthandler.cancel_dump_traceback_later()
            self.faulthandler = False
        elif not self.faulthandler:
            self.faulthandler = _arm_hard_limit(left)

    def cancel(self) -> None:
        if self.exit_timer is not None:
            self.exit_timer.cancel()
        if self.faulthandler:
            faulthandler.cancel_dump_traceback_later()


def _arm_hard_limit(seconds: float) -> bool:
    """faulthandler's exit after ``seconds`` (stacks on stderr); False if no stderr has a
    file descriptor to write them to."""
    for stream in (sys.stderr, sys.__stderr__):
        try:
            faulthandler.dump_traceback_later(seconds, exit=True, file=stream)
            return True
        except (AttributeError, ValueError, OSError):  # no fileno (a replaced stderr)
            continue
    return False


def _leave_stuck_shutdown() -> None:
    print(
        f"shutdown did not finish within {WATCHDOG_S:g} s; leaving now",
        file=sys.stderr,
        flush=True,
    )
    sys.stdout.flush()
    os._exit(0)


def _quiet_excepthook(args) -> None:
    # After the shutdown began, a worker thread that was between two RPC queries can hit
    # the closing node (destroyed publisher, invalid context): expected, one line at most.
    if args.exc_type is SystemExit:
        return
    print(
        f"{args.thread.name if args.thread else 'thread'} stopped by the shutdown: "
        f"{args.exc_type.__name__}",
        file=sys.stderr,
        flush=True,
    )


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _params_file_problem(argv: Sequence[str]) -> str | None:
    """Why a ``--params-file`` of ``argv`` cannot be read (missing, not YAML), or None."""
    import yaml

    for flag, path in zip(argv, argv[1:]):
        if flag != "--params-file":
            continue
        try:
            with open(path) as f:
                yaml.safe_load(f)
        except OSError as exc:
            return f"--params-file {path}: {exc.strerror or exc}"
        except yaml.YAMLError as exc:
            return f"--params-file {path}: not YAML ({' '.join(str(exc).split())})"
    return None
