"""The one process supervisor: ``cst-ros launch``, the bag pipeline, the tests and benches.

:class:`Supervisor` starts commands, each as its own OS process in a process group of its
own (not the terminal's foreground group): Ctrl-C in the terminal reaches only the
supervising process, which then
stops the processes in order, and a process's whole tree can be signalled through its group.
The venv's ``python`` re-executes itself once at start-up (to set ``LD_LIBRARY_PATH``) with
``os.execve``: the PID, session and process group stay the same, so signalling by PID/group
is reliable from the first moment.

Its three verbs: :meth:`Supervisor.start`, :meth:`Supervisor.wait_until` (a predicate, while
watching every process: the first one that ends ends the wait with one line) and
:meth:`Supervisor.stop`, which escalates per group: SIGINT (rclpy shuts down cleanly), then
SIGTERM, then SIGKILL, each after a timeout; leftover members of a group are killed too, so
nothing is orphaned.

Importing this module does not import rclpy (only :func:`wait_for_graph` does, lazily), so
the CLI and tests can pick a domain id first.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import random
import select
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TextIO

from cst_ros.ros.shutdown import SIGINT_GRACE_S

# ROS 2 documents 0..101 as safe on every OS (higher ids collide with the
# ephemeral port range on some); 0 is everybody's default, so skip it.
DOMAIN_ID_RANGE = (1, 101)
# Popen arguments for "a process group of its own" (process_group: Python >= 3.11)
_OWN_PROCESS_GROUP = (
    {"process_group": 0} if sys.version_info >= (3, 11) else {"preexec_fn": os.setpgrp}
)
DEFAULT_DISCOVERY_RANGE = "LOCALHOST"
_GRAPH_RECHECK_S = 0.1


def domain_in_use(domain_id: int, participants: int = 10) -> bool:
    """True if a DDS participant of ``domain_id`` runs on this host (Fast DDS port check)."""
    return _domain_in_use(domain_id, participants)


def _domain_in_use(domain_id: int, participants: int = 4) -> bool:
    # Fast DDS (RTPS port mapping) binds unicast discovery port
    # 7400 + 250*domain + 10 + 2*participant without SO_REUSEADDR: if we
    # cannot bind it, a participant of that domain runs on this host.
    import socket

    for participant in range(participants):
        port = 7410 + 250 * domain_id + 2 * participant
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            try:
                sock.bind(("0.0.0.0", port))
            except OSError:
                return True
    return False


def pick_domain_id(rng: random.Random | None = None, hold: bool = False) -> int:
    """A random ROS_DOMAIN_ID in :data:`DOMAIN_ID_RANGE` with no local participant.

    The pick is reserved on this host for :data:`RESERVE_S` seconds (a lock file), so that
    two processes picking at the same moment (parallel test workers, two launches) do not
    both take a domain that neither has started a participant in yet: a pytest-xdist run
    lost a test so ("ROS_DOMAIN_ID 47 already has participants").  ``hold`` keeps the
    reservation for the life of the process instead: for a domain used on and off all
    along (a test worker's own), where a pick by another process between two uses would
    find it empty.
    """
    rng = rng or random.SystemRandom()
    candidates = list(range(DOMAIN_ID_RANGE[0], DOMAIN_ID_RANGE[1] + 1))
    rng.shuffle(candidates)
    _release_old_reservations()
    for domain_id in candidates:
        if not _reserve(domain_id, math.inf if hold else time.monotonic()):
            continue
        if not _domain_in_use(domain_id):
            return domain_id
        _release(domain_id)
    raise RuntimeError(f"every ROS_DOMAIN_ID in {DOMAIN_ID_RANGE} is in use on this host")


# long enough for the picker to start its first participant, whose port then shows the
# domain in use; short enough that a process picking many (a test worker) does not hold
# the whole range
RESERVE_S = 60.0
_reserved: dict[int, tuple[int, float]] = {}  # domain -> (locked fd, when; inf: held)


def _reserve(domain_id: int, when: float) -> bool:
    """Lock ``domain_id``'s reservation file; False if another pick holds it."""
    import fcntl
    import tempfile

    directory = os.path.join(tempfile.gettempdir(), "cst_ros_domains")
    try:
        os.makedirs(directory, exist_ok=True)
        fd = os.open(os.path.join(directory, f"{domain_id}.lock"), os.O_RDWR | os.O_CREAT, 0o666)
    except OSError:
        return True  # no place for reservations: the port check alone decides
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return False
    _reserved[domain_id] = (fd, when)
    return True


def _release(domain_id: int) -> None:
    entry = _reserved.pop(domain_id, None)
    if entry is not None:
        os.close(entry[0])  # closing the last descriptor drops the lock


def _release_old_reservations() -> None:
    now = time.monotonic()
    for domain_id, (_fd, when) in list(_reserved.items()):
        if now - when > RESERVE_S:
            _release(domain_id)


def ros_env(
    base: Mapping[str, str] | None = None,
    *,
    domain_id: int | None = None,
    discovery_range: str | None = DEFAULT_DISCOVERY_RANGE,
) -> dict[str, str]:
    """Environment for node processes: ``base`` (default ``os.environ``) plus ROS settings.

    ``domain_id`` None keeps ``ROS_DOMAIN_ID`` of ``base`` or picks a free one;
    ``discovery_range`` None keeps ``base``'s ``ROS_AUTOMATIC_DISCOVERY_RANGE``.
    """
    env = dict(os.environ if base is None else base)
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    elif not env.get("ROS_DOMAIN_ID"):
        env["ROS_DOMAIN_ID"] = str(pick_domain_id())
    if discovery_range is not None:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery_range
    # Output goes to a pipe: without this Python block-buffers print().
    env["PYTHONUNBUFFERED"] = "1"
    return env


@contextlib.contextmanager
def _ros_environ(env: Mapping[str, str] | None):
    # rcl reads discovery settings from the process environment at init; make
    # the helper node see the same ROS_* settings as the launched nodes.
    if env is None:
        yield
        return
    saved = {k: v for k, v in os.environ.items() if k.startswith("ROS_")}
    try:
        for k in saved:
            if k not in env:
                del os.environ[k]
        os.environ.update({k: v for k, v in env.items() if k.startswith("ROS_")})
        yield
    finally:
        for k in [k for k in os.environ if k.startswith("ROS_")]:
            del os.environ[k]
        os.environ.update(saved)


def _absolute(name: str) -> str:
    return name if name.startswith("/") else "/" + name


def wait_for_graph(
    *,
    nodes: Iterable[str] = (),
    topics: Iterable[str] = (),
    services: Iterable[str] = (),
    timeout: float = 10.0,
    env: Mapping[str, str] | None = None,
    abort: Callable[[], str | None] | None = None,
) -> None:
    """Block until all given nodes, topics and services are in the ROS graph.

    Names are absolute (a relative name is taken under ``/``). A private
    helper node (own rclpy context, configured from ``env``'s ``ROS_*``
    variables or the process environment) re-queries the graph whenever it
    wakes: on a matched event of its ``/rosout`` and ``/parameter_events``
    subscriptions (every new node publishes on both) and at the latest every
    0.1 s, because rclpy exposes no graph guard condition to wait on.

    ``abort()``, if given, is called on every wake-up; a message returned
    by it ends the wait with ``RuntimeError`` (e.g. a node process died).

    Raises
    ------
    TimeoutError
        After ``timeout`` seconds, listing what is still missing.
    RuntimeError
        ``abort`` returned a message.
    """
    import rclpy
    from rcl_interfaces.msg import Log, ParameterEvent
    from rclpy.context import Context
    from rclpy.event_handler import SubscriptionEventCallbacks
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data

    want = {
        "nodes": {_absolute(n) for n in nodes},
        "topics": {_absolute(t) for t in topics},
        "services": {_absolute(s) for s in services},
    }
    deadline = time.monotonic() + timeout
    context = Context()
    with _ros_environ(env):
        domain = (env or os.environ).get("ROS_DOMAIN_ID")
        rclpy.init(args=[], context=context, domain_id=int(domain) if domain else None)
        try:
            node = Node(
                f"_cst_graph_wait_{uuid.uuid4().hex[:12]}",
                context=context,
                use_global_arguments=False,
                start_parameter_services=False,
                enable_rosout=False,
            )
        except Exception:
            context.try_shutdown()
            raise
    executor = SingleThreadedExecutor(context=context)
    try:
        events = SubscriptionEventCallbacks(matched=lambda _status: None)
        # Best effort + volatile matches any publisher; raw skips decoding.
        for msg_type, topic in ((Log, "/rosout"), (ParameterEvent, "/parameter_events")):
            node.create_subscription(
                msg_type,
                topic,
                lambda _msg: None,
                qos_profile_sensor_data,
                event_callbacks=events,
                raw=True,
            )
        executor.add_node(node)
        while True:
            have = {
                "nodes": {
                    _absolute(f"{ns.rstrip('/')}/{name}")
                    for name, ns in node.get_node_names_and_namespaces()
                },
                "topics": {t for t, _ in node.get_topic_names_and_types()},
                "services": {s for s, _ in node.get_service_names_and_types()},
            }
            missing = {kind: sorted(want[kind] - have[kind]) for kind in want}
            if not any(missing.values()):
                return
            reason = abort() if abort is not None else None
            if reason:
                raise RuntimeError(reason)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                what = "; ".join(f"{k}: {', '.join(v)}" for k, v in missing.items() if v)
                raise TimeoutError(f"not in the ROS graph after {timeout:g} s: {what}")
            executor.spin_once(timeout_sec=min(remaining, _GRAPH_RECHECK_S))
    finally:
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()


# A process stopped by a signal (SIGSTOP, SIGTSTP; a debugger's stop) this long is named
# as frozen: it cannot answer, and nothing tells its peers (their RPCs only time out)
FROZEN_AFTER_S = 5.0


def process_state(pid: int) -> str | None:
    """The state letter of process ``pid`` (``R``, ``S``, ``T`` stopped, ``Z``...), or None."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (dead, not yet reaped)."""
    return process_state(pid) not in (None, "Z")


def _group_members(pgid: int) -> list[int] | None:
    """Live (non-zombie) processes of group ``pgid``; None where /proc is missing."""
    if not os.path.isdir("/proc"):
        return None
    members = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                state, _ppid, pgrp = f.read().rsplit(")", 1)[1].split()[:3]
        except (OSError, ValueError):
            continue  # exited meanwhile
        if int(pgrp) == pgid and state != "Z":
            members.append(int(entry))
    return members


def _wait_gone(pids: Iterable[int], timeout: float) -> None:
    # pidfds become readable when a process exits, also for non-children.
    fds = []
    for pid in pids:
        try:
            fds.append(os.pidfd_open(pid))
        except (ProcessLookupError, AttributeError, OSError):
            pass  # already gone, or no pidfd support: nothing to wait on
    deadline = time.monotonic() + timeout
    try:
        pending = list(fds)
        while pending and (remaining := deadline - time.monotonic()) > 0:
            ready, _, _ = select.select(pending, [], [], remaining)
            pending = [fd for fd in pending if fd not in ready]
    finally:
        for fd in fds:
            os.close(fd)


class LineBuffer:
    """An output sink (``write``/``flush``) that keeps every line and can be waited on.

    Parameters
    ----------
    on_line : callable, optional
        Called with each complete line (without its newline) as it arrives, in the
        writing thread: e.g. to watch a process's output for a state.

    Pass it as a :class:`Supervisor`'s ``output`` (all processes, ``[name] `` prefixed) or
    as one process's ``output`` in :meth:`Supervisor.start` (its lines as they are).
    """

    def __init__(self, on_line: Callable[[str], None] | None = None):
        self.on_line = on_line
        self._text: list[str] = []
        self._partial = ""
        self._cond = threading.Condition()

    def write(self, s: str) -> int:
        with self._cond:
            self._text.append(s)
            *done, self._partial = (self._partial + s).split("\n")
            self._cond.notify_all()
        if self.on_line is not None:
            for line in done:
                self.on_line(line)
        return len(s)

    def flush(self) -> None:
        """Nothing is buffered."""

    def text(self) -> str:
        """Everything written so far."""
        with self._cond:
            return "".join(self._text)

    def count(self, needle: str) -> int:
        """How often ``needle`` was written."""
        return self.text().count(needle)

    def wait_for(self, needle: str, timeout: float = 5.0, times: int = 1) -> bool:
        """Wait until ``needle`` was written ``times`` times; False after ``timeout`` s."""
        return self.wait_text(lambda text: text.count(needle) >= times, timeout)

    def wait_text(self, predicate: Callable[[str], bool], timeout: float) -> bool:
        """Wait until ``predicate(everything written)`` holds; False after ``timeout`` s."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate("".join(self._text)), timeout)


class _Proc:
    __slots__ = ("name", "popen", "threads", "last_lines", "output")

    def __init__(self, name: str, popen: subprocess.Popen, output: TextIO | None):
        self.name = name
        self.popen = popen
        self.output = output  # None: the supervisor's output, prefixed
        self.threads: list[threading.Thread] = []
        self.last_lines: collections.deque[str] = collections.deque(maxlen=5)


def describe_returncode(code: int) -> str:
    """'exited with code 1' or 'was killed by SIGKILL'."""
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


class ProcessEnded(RuntimeError):
    """A supervised process ended while :meth:`Supervisor.wait_until` waited.

    The message is one line per ended process (:meth:`Supervisor.exit_reason`), e.g.
    ``mapper (pid 4711) was killed by SIGKILL``; ``names`` are the processes that ended.
    """

    def __init__(self, reason: str, names: Sequence[str]):
        super().__init__(reason)
        self.names = list(names)


class Supervisor:
    """Start processes, prefix their output, wait while watching them, stop them all.

    Parameters
    ----------
    domain_id : int, optional
        Default: ``ROS_DOMAIN_ID`` from the environment, else a free random one.
    discovery_range : str or None
        ``ROS_AUTOMATIC_DISCOVERY_RANGE`` for the processes (None: inherit).
    env : mapping, optional
        Base environment (default ``os.environ``).
    output : text stream, optional
        Where prefixed lines go (default ``sys.stdout``).
    sigint_timeout, sigterm_timeout : float
        Seconds to wait after SIGINT, then after SIGTERM, before escalating (the SIGINT
        grace bounds a node's whole stop: :mod:`cst_ros.ros.shutdown`).

    Examples
    --------
    >>> with Supervisor() as sup:                                # doctest: +SKIP
    ...     sup.start('mapper', [sys.executable, '-m', 'cst_ros.nodes.mapper_node',
    ...                          '--ros-args', '-r', '__ns:=/target'])
    ...     sup.wait_for_graph(nodes=['/target/mapper'])
    ...     sup.wait_until(lambda: result_arrived(), timeout=60)   # ProcessEnded if one ends
    ... # leaving the block stops every process (SIGINT, SIGTERM, SIGKILL)
    """

    def __init__(
        self,
        *,
        domain_id: int | None = None,
        discovery_range: str | None = DEFAULT_DISCOVERY_RANGE,
        env: Mapping[str, str] | None = None,
        output: TextIO | None = None,
        sigint_timeout: float = SIGINT_GRACE_S,
        sigterm_timeout: float = 3.0,
    ):
        self.env = ros_env(env, domain_id=domain_id, discovery_range=discovery_range)
        self.domain_id = int(self.env["ROS_DOMAIN_ID"])
        self.sigint_timeout = sigint_timeout
        self.sigterm_timeout = sigterm_timeout
        self._output = output or sys.stdout
        self._out_lock = threading.Lock()
        self._procs: dict[str, _Proc] = {}
        self._stopped_since: dict[str, float] = {}  # name -> when first seen stopped
        # set by the reaper threads and by notify(): wakes wait_until()
        self._changed = threading.Event()

    # -- starting ------------------------------------------------------------
    def start(
        self,
        name: str,
        cmd: Sequence[str],
        *,
        env: Mapping[str, str] | None = None,
        cwd: str | None = None,
        output: TextIO | None = None,
    ) -> subprocess.Popen:
        """Start ``cmd`` as process ``name`` (its own process group).

        ``env`` entries are added to the supervisor's environment; ``output`` (default:
        the supervisor's, each line prefixed ``[name] ``) receives the process's stdout and
        stderr lines as they are. Call it from a thread that lives as long as the process:
        Linux sends the parent-death signal when the creating thread ends.
        """
        if name in self._procs:
            raise ValueError(f"a process named '{name}' was already started")
        # The supervisor's pid lets run_node() nodes exit if it dies without stopping
        # them (Linux parent-death signal, see runner.py).
        child_env = {**self.env, **(env or {}), "CST_ROS_SUPERVISOR_PID": str(os.getpid())}
        popen = subprocess.Popen(
            list(cmd),
            env=child_env,
            cwd=cwd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            # its own process group (pgid == pid) in our session, not a session of its own:
            # with the kernel's sched_autogroup (on by default) every session is its own
            # CPU-fairness group, so a recorder in a session of its own got at most its
            # group's share next to a busy publisher (bench_bag --offer 10: 1 MiB messages
            # dropped in 6 of 9 runs; with autogroup off 0 of 5; in our session 1 of 5)
            **_OWN_PROCESS_GROUP,
        )
        proc = _Proc(name, popen, output)
        self._procs[name] = proc
        for target in (self._pump, self._reap):
            thread = threading.Thread(
                target=target,
                args=(proc,),
                daemon=True,
                name=f"supervise-{name}-{target.__name__[1:]}",
            )
            thread.start()
            proc.threads.append(thread)
        self._print(name, f"started pid {popen.pid}: {' '.join(cmd)}")
        return popen

    def _print(self, name: str, line: str) -> None:
        with self._out_lock:
            self._output.write(f"[{name}] {line}\n")
            self._output.flush()

    def _pump(self, proc: _Proc) -> None:
        for raw in proc.popen.stdout:
            line = raw.decode("utf-8", "replace").rstrip("\r\n")
            if line.strip():
                proc.last_lines.append(line)
            if proc.output is None:
                self._print(proc.name, line)
            else:
                proc.output.write(line + "\n")
        proc.popen.stdout.close()

    def _reap(self, proc: _Proc) -> None:
        code = proc.popen.wait()
        self._print(proc.name, f"exited with code {code}")
        self._changed.set()

    # -- querying ------------------------------------------------------------
    @property
    def processes(self) -> dict[str, subprocess.Popen]:
        """Started processes by name."""
        return {name: p.popen for name, p in self._procs.items()}

    def returncodes(self) -> dict[str, int | None]:
        """Exit code per process, None while running."""
        return {name: p.popen.poll() for name, p in self._procs.items()}

    def exit_reason(self, name: str) -> str:
        """One line on how process ``name`` ended, with its last output line if it exited
        by itself (that is usually its error message)."""
        proc = self._procs[name]
        code = proc.popen.poll()
        if code is None:
            return f"{name} (pid {proc.popen.pid}) is running"
        reason = f"{name} (pid {proc.popen.pid}) {describe_returncode(code)}"
        if code > 0:
            proc.threads[0].join(timeout=1.0)  # the pump: the process's last lines
            if proc.last_lines:
                reason += f": {proc.last_lines[-1].strip()}"
        return reason

    def ended(self) -> str | None:
        """One line on the processes that ended (``; ``-joined), or None while all run."""
        gone = [name for name, code in self.returncodes().items() if code is not None]
        return "; ".join(self.exit_reason(name) for name in gone) or None

    def frozen(self) -> tuple[str, str] | None:
        """(name, one line) of a process stopped by a signal for ``FROZEN_AFTER_S`` s or
        more (``/proc``: state T or t), or None.  Checked with every ``wait_until`` poll."""
        now = time.monotonic()
        for name, proc in self._procs.items():
            state = process_state(proc.popen.pid) if proc.popen.poll() is None else None
            if state not in ("T", "t"):
                self._stopped_since.pop(name, None)
                continue
            since = self._stopped_since.setdefault(name, now)
            if now - since >= FROZEN_AFTER_S:
                return name, (
                    f"{name} (pid {proc.popen.pid}) stopped responding (stopped by a signal, "
                    f"e.g. SIGSTOP, for {now - since:.0f} s)"
                )
        return None

    # -- waiting -------------------------------------------------------------
    def notify(self) -> None:
        """Wake :meth:`wait_until` to check its predicate again (from any thread)."""
        self._changed.set()

    def wait_until(
        self,
        predicate: Callable[[], object],
        timeout: float | None = None,
        *,
        what: str = "the condition",
        poll: float = 0.1,
    ) -> object:
        """Block until ``predicate()`` is true while watching every process.

        ``predicate`` is checked at once, after every :meth:`notify` and process end, and
        at the latest every ``poll`` seconds (a flag set by a signal handler is seen then).

        Returns
        -------
        object
            The predicate's (true) value.

        Raises
        ------
        ProcessEnded
            A process ended first (also one that ended before the call): one line.
        TimeoutError
            ``timeout`` seconds passed: ``timed out after T s waiting for <what>``.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self._changed.clear()
            value = predicate()
            if value:
                return value
            reason = self.ended()
            if reason:
                gone = [n for n, c in self.returncodes().items() if c is not None]
                raise ProcessEnded(reason, gone)
            frozen = self.frozen()
            if frozen:
                raise ProcessEnded(frozen[1], [frozen[0]])
            remaining = poll if deadline is None else min(poll, deadline - time.monotonic())
            if remaining <= 0:
                raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
            self._changed.wait(remaining)

    def run_to_end(
        self,
        name: str,
        cmd: Sequence[str],
        *,
        timeout: float | None = None,
        cwd: str | None = None,
        on_line: Callable[[str], None] | None = None,
    ) -> tuple[int, str]:
        """Start ``cmd`` as process ``name`` and wait for its end; (exit code, its output).

        The other processes keep running (one of them ending does not end this wait).
        After ``timeout`` seconds the process is stopped (SIGINT, SIGTERM, SIGKILL) and
        TimeoutError raised.
        """
        out = LineBuffer(on_line)
        proc = self.start(name, cmd, cwd=cwd, output=out)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.stop([name])
            raise TimeoutError(f"{name} still ran after {timeout:g} s: stopped") from None
        self._procs[name].threads[0].join(timeout=2.0)  # the pump: all of its output
        return proc.returncode, out.text()

    def wait_for_graph(
        self,
        *,
        nodes: Iterable[str] = (),
        topics: Iterable[str] = (),
        services: Iterable[str] = (),
        timeout: float = 10.0,
        abort: Callable[[], str | None] | None = None,
    ) -> None:
        """:func:`wait_for_graph` in the processes' domain; RuntimeError if one ends or
        ``abort()`` returns a reason."""

        def dead() -> str | None:
            reason = self.ended() or (self.frozen() or (None, None))[1]
            if reason:
                return f"{reason} while starting"
            return abort() if abort is not None else None

        wait_for_graph(
            nodes=nodes,
            topics=topics,
            services=services,
            timeout=timeout,
            env=self.env,
            abort=dead,
        )

    # -- stopping ------------------------------------------------------------
    def _signal_groups(self, procs: Iterable[_Proc], sig: int) -> None:
        for proc in procs:
            try:
                os.killpg(proc.popen.pid, sig)  # pgid == pid: own process group
            except (ProcessLookupError, PermissionError):
                continue  # the group is empty already: nothing to signal

    def _wait_all(self, procs: list[_Proc], timeout: float) -> list[_Proc]:
        deadline = time.monotonic() + timeout
        for proc in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):  # the caller escalates
                proc.popen.wait(max(0.0, deadline - time.monotonic()))
        return [p for p in procs if p.popen.poll() is None]

    def stop(self, names: Iterable[str] | None = None, *, prompt: bool = False) -> dict[str, int]:
        """Stop processes ``names`` (default: all), each group in turn SIGINT, SIGTERM,
        SIGKILL; returns their exit codes. Stopping some first gives an order (the
        launch stops the nodes before the recorder). ``prompt``: begin with SIGTERM (a
        cst_ros node then waits at most 0.5 s for acknowledgements, see ``run_node``)."""
        chosen = list(self._procs.values()) if names is None else [self._procs[n] for n in names]
        alive = [p for p in chosen if p.popen.poll() is None]
        steps = [
            (signal.SIGINT, self.sigint_timeout),
            (signal.SIGTERM, self.sigterm_timeout),
            (signal.SIGKILL, 5.0),
        ]
        for i, (sig, timeout) in enumerate(steps[1:] if prompt else steps):
            if not alive:
                break
            if i > 0:
                still = ", ".join(p.name for p in alive)
                self._print("launch", f"{still} still running: sending {signal.Signals(sig).name}")
            self._signal_groups(alive, sig)
            # a stopped (frozen) process takes no signal but SIGKILL until it continues
            self._signal_groups(alive, signal.SIGCONT)
            alive = self._wait_all(alive, timeout)
        # Children a process left behind keep its group alive after it exited (so the
        # group id cannot have been reused): kill them too.
        for proc in chosen:
            members = _group_members(proc.popen.pid)
            if members is None or members:
                if members:
                    self._print(proc.name, f"killing leftover processes {members}")
                self._signal_groups([proc], signal.SIGKILL)
                _wait_gone(members or [], timeout=2.0)
        for proc in chosen:
            for thread in proc.threads:
                thread.join(timeout=2.0)
        return {p.name: p.popen.returncode for p in chosen}

    def close(self) -> None:
        """Stop every process (idempotent)."""
        self.stop()

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
