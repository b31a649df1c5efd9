"""A timer in C that ends the process with exit code 0: the bound on the DDS teardown.

Destroying the last node deletes the DDS participant, and Fast DDS 2.14 can busy-wait
there with the GIL held (``DomainParticipantImpl::set_listener``, eProsima/Fast-DDS#6513):
no Python timer runs then, and faulthandler's C timer (``runner._arm_hard_limit``) can
only leave with code 1, which ``ros2 launch`` reports as "process has died" although the
node had finished its work (its final counts acknowledged). Armed just before that
teardown, this timer runs in a thread of its own that glibc starts
(``timer_create(SIGEV_THREAD)``): at the deadline one line on stdout, then ``_exit(0)``.
Peers drop the undeleted participant at the end of its lease (``network.LEASE_SECONDS``).

Linux/glibc only; :func:`arm` returns None where it cannot (the caller keeps
faulthandler then).
"""

from __future__ import annotations

import ctypes
import ctypes.util

_CLOCK_MONOTONIC = 1
_SIGEV_THREAD = 2
# the line comes first and the exit 50 ms later: two timers, each runs in a new thread
_SAY_EXIT_GAP_S = 0.05


class _Sigval(ctypes.Union):
    _fields_ = [("sival_int", ctypes.c_int), ("sival_ptr", ctypes.c_void_p)]


class _Sigevent(ctypes.Structure):
    # glibc's struct sigevent: 64 bytes, the SIGEV_THREAD members after notify
    _fields_ = [
        ("sigev_value", _Sigval),
        ("sigev_signo", ctypes.c_int),
        ("sigev_notify", ctypes.c_int),
        ("sigev_notify_function", ctypes.c_void_p),
        ("sigev_notify_attributes", ctypes.c_void_p),
        ("_pad", ctypes.c_byte * 32),
    ]


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


def _libc():
    libc = ctypes.CDLL(None, use_errno=True)
    if not hasattr(libc, "timer_create"):  # glibc < 2.34: in librt
        libc = ctypes.CDLL(ctypes.util.find_library("rt") or "librt.so.1", use_errno=True)
    timer_p = ctypes.POINTER(ctypes.c_void_p)
    libc.timer_create.argtypes = [ctypes.c_int, ctypes.POINTER(_Sigevent), timer_p]
    libc.timer_settime.argtypes = [
        ctypes.c_void_p,
        ctypes.c_int,
        ctypes.POINTER(_Itimerspec),
        ctypes.c_void_p,
    ]
    libc.timer_delete.argtypes = [ctypes.c_void_p]
    return libc, ctypes.CDLL(None)


class ExitTimer:
    """Say ``line`` and ``_exit(0)`` after ``seconds`` unless :meth:`cancel` came first."""

    def __init__(self, seconds: float, line: str):
        self._libc, libc = _libc()
        self._timers = []
        # kept referenced: glibc reads the string when the timer fires
        self._line = ctypes.create_string_buffer(line.encode())
        stdout = ctypes.c_void_p.in_dll(libc, "stdout")
        libc.setvbuf(stdout, None, 2, 0)  # _IONBF: puts writes at once (stdout is a pipe)
        calls = (
            (seconds, ctypes.cast(libc.puts, ctypes.c_void_p), ctypes.addressof(self._line)),
            (seconds + _SAY_EXIT_GAP_S, ctypes.cast(libc._exit, ctypes.c_void_p), 0),
        )
        try:
            for delay, function, argument in calls:
                self._timers.append(self._start(delay, function, argument))
        except OSError:
            self.cancel()  # never the line without the exit
            raise

    def _start(self, delay, function, argument):
        ev = _Sigevent()
        ev.sigev_notify = _SIGEV_THREAD
        ev.sigev_notify_function = function
        ev.sigev_value.sival_ptr = argument
        timer = ctypes.c_void_p()
        if self._libc.timer_create(_CLOCK_MONOTONIC, ctypes.byref(ev), ctypes.byref(timer)):
            raise OSError(ctypes.get_errno(), "timer_create failed")
        when = _Itimerspec()
        when.it_value.tv_sec = int(delay)
        when.it_value.tv_nsec = int((delay - int(delay)) * 1e9)
        if self._libc.timer_settime(timer, 0, ctypes.byref(when), None):
            self._libc.timer_delete(timer)
            raise OSError(ctypes.get_errno(), "timer_settime failed")
        return timer

    def cancel(self) -> None:
        """Disarm (idempotent)."""
        while self._timers:
            self._libc.timer_delete(self._timers.pop())


def arm(seconds: float, line: str) -> ExitTimer | None:
    """An armed :class:`ExitTimer`, or None where the platform has no such timer."""
    try:
        return ExitTimer(max(seconds, 0.0), line)
    except (OSError, AttributeError, ValueError):
        return None
