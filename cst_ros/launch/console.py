"""What `cst-ros launch` shows: concise progress on the console, the nodes' full logs in
the run folder.

The supervisor writes every process line as ``[process] line``; :class:`RunLog` keeps each
in ``runs/<name>/logs/<process>.log`` (and all of them, in order, in ``launch.log``) and
echoes to the console only what a user must see: warnings, errors, anything a process
printed outside rclpy's logger (a traceback, a one-line fatal error), a non-zero exit.
``--verbose`` echoes every line, as the supervisor alone would.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import threading
from typing import TextIO

# rclpy's console format: "[INFO] [1797800022.0396] [node]: text"
_ROUTINE_LOG = re.compile(r"^\[(DEBUG|INFO)\] \[\d+(\.\d+)?\] \[")
# the supervisor's own lines of a process that started or ended normally
_ROUTINE_SUPERVISOR = re.compile(r"^(started pid \d+: |exited with code 0$)")
_PREFIX = re.compile(r"^\[([\w.-]+)\] (.*)$", re.S)


def routine(line: str) -> bool:
    """Whether a process line (without its ``[process] `` prefix) is routine: an INFO or
    DEBUG log line, or a normal start or end; everything else is shown."""
    return bool(_ROUTINE_LOG.match(line) or _ROUTINE_SUPERVISOR.match(line))


class RunLog:
    """A text stream for :class:`cst_ros.ros.supervisor.Supervisor` output.

    directory : where the logs go (created on the first line); None keeps no files.
    verbose : echo every line, not only the non-routine ones.
    console : the echo's stream (default: stdout).
    """

    def __init__(
        self, directory: str | None, verbose: bool = False, console: TextIO | None = None
    ):
        self.directory, self.verbose = directory, verbose
        self.console = console or sys.stdout
        self._files: dict[str, TextIO] = {}
        self._lock = threading.Lock()
        self._failed: str | None = None  # why the logs could not be written

    def write(self, text: str) -> int:
        for line in text.splitlines():
            self._line(line)
        return len(text)

    def flush(self) -> None:
        self.console.flush()

    def say(self, text: str) -> None:
        """A progress line of the launch itself: on the console and in launch.log."""
        with self._lock:
            self._to_file("launch", text)
            print(text, file=self.console, flush=True)

    def _line(self, line: str) -> None:
        m = _PREFIX.match(line)
        process, rest = (m.group(1), m.group(2)) if m else ("launch", line)
        with self._lock:
            self._to_file(process, line)
            if self.verbose or self._failed or not routine(rest):
                print(line, file=self.console, flush=True)

    def _to_file(self, process: str, line: str) -> None:
        if self.directory is None or self._failed:
            return
        try:
            for name in {process, "launch"}:
                f = self._files.get(name)
                if f is None:
                    os.makedirs(self.directory, exist_ok=True)
                    f = self._files[name] = open(
                        os.path.join(self.directory, f"{name}.log"), "a", buffering=1
                    )
                f.write(line + "\n")
        except OSError as exc:  # a full disk must not cost the run its console
            self._failed = f"{type(exc).__name__}: {exc.strerror or exc}"
            note = f"the nodes' logs cannot be written to {self.directory} ({self._failed})"
            print(
                f"cst-ros launch: {note}; every line is shown here from now on",
                file=self.console,
                flush=True,
            )

    def close(self) -> None:
        with self._lock:
            for f in self._files.values():
                with contextlib.suppress(OSError):
                    f.close()
            self._files.clear()
