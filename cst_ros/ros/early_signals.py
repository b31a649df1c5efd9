"""The one shutdown path of every cst_ros process: SIGINT/SIGTERM set a stop flag.

Two parts, both light enough to import first (only the standard library):

* At import, in a ROS node process (one started with ``--ros-args``, as every launcher
  does; never in a program that merely imports the nodes: tests, the CLI), SIGINT/SIGTERM
  are remembered, not raised. A node process spends its first second or more importing
  numpy, scipy and rclpy; a launcher that stops the graph in that window (Ctrl-C right after
  the start) used to get a KeyboardInterrupt traceback from the middle of an import.
  ``cst_ros/nodes/__init__.py`` imports this module first.
* :func:`stop_on_signals`: the handlers every process runs under afterwards (``run_node``,
  the recorder, the player, ``cst-ros launch``). A signal only sets the yielded event: the
  spin loop ends and the process shuts down in order (rclpy's own handlers would shut the
  context down at once, under the feet of threads still publishing). A signal that came
  during the imports sets it at once. The previous handlers come back on exit. The event
  says which signal came first (``stop.signum``): SIGTERM asks for a prompt stop
  (``run_node`` then does not linger for acknowledgements, see ``cst_ros.ros.runner``).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
received = None  # the first signal number, once one arrived


def _remember(signum: int, _frame: object) -> None:
    global received
    if received is None:
        received = signum


if "--ros-args" in sys.argv and threading.current_thread() is threading.main_thread():
    for _sig in STOP_SIGNALS:
        signal.signal(_sig, _remember)


class StopEvent(threading.Event):
    """A :class:`threading.Event` that also keeps the first stop signal's number."""

    def __init__(self) -> None:
        super().__init__()
        self.signum: int | None = None

    def set_by(self, signum: int) -> None:
        """Set the event; remember ``signum`` if it is the first signal."""
        if self.signum is None:
            self.signum = signum
        self.set()


@contextlib.contextmanager
def stop_on_signals(
    on_signal: Callable[[int], None] | None = None,
) -> Iterator[StopEvent]:
    """SIGINT/SIGTERM set the yielded event while the block runs; then the old handlers.

    Parameters
    ----------
    on_signal : callable, optional
        Called with the signal number after the event is set, in the main thread (it may
        raise, e.g. KeyboardInterrupt to break out of a blocking start-up).

    Outside the main thread (where Python cannot install handlers) the event is only set
    by a signal that arrived during the imports; the caller's own stop logic applies.
    """
    stop = StopEvent()
    if received is not None:
        stop.set_by(received)  # asked to stop while the modules were being imported

    def handler(signum: int, _frame: object) -> None:
        stop.set_by(signum)
        if on_signal is not None:
            on_signal(signum)

    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, handler) for sig in STOP_SIGNALS}
    try:
        yield stop
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
