"""Log lines that a flood of bad messages cannot multiply.

A node that rejects a malformed message logs why; a publisher sending the same
malformed message at 100 Hz would otherwise fill the log (9532 warnings in 20 s
were measured for requests without an id). rclpy's own ``throttle_duration_sec``
throttles per call site, so every topic of a node would share one budget; here
each ``key`` (typically the topic) has its own.
"""

from __future__ import annotations

import threading
import time
from typing import Any

#: Seconds between two lines of the same key; the later line counts what was held back.
DEFAULT_PERIOD = 10.0
# Keys are remembered this many at a time: a sender varying its mistake cannot grow
# the table without bound (forgetting only means one extra line).
_MAX_KEYS = 1024


class ThrottledLog:
    """The first line of each key at once, then at most one per ``period`` seconds."""

    def __init__(self, logger: Any, period: float = DEFAULT_PERIOD):
        self._logger = logger
        self._period = period
        self._lock = threading.Lock()
        self._last: dict = {}  # key -> monotonic time of the last emitted line
        self._held: dict = {}  # key -> lines held back since then

    def _admit(self, key):
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self._period:
                self._held[key] = self._held.get(key, 0) + 1
                return None
            if key not in self._last and len(self._last) >= _MAX_KEYS:
                self._last.clear()
                self._held.clear()
            self._last[key] = now
            return self._held.pop(key, 0)

    def _emit(self, level, key, text):
        held = self._admit(key)
        if held is None:
            return False
        if held:
            text = f"{text} [{held} similar line(s) suppressed in the last {self._period:g} s]"
        # rclpy remembers the severity of each call site and raises if it changes,
        # so each severity needs a line of its own
        if level == "warning":
            self._logger.warning(text)
        else:
            self._logger.error(text)
        return True

    def warning(self, key: str, text: str) -> bool:
        """Log ``text`` as a warning unless ``key`` was logged less than a period ago."""
        return self._emit("warning", key, text)

    def error(self, key: str, text: str) -> bool:
        """Log ``text`` as an error unless ``key`` was logged less than a period ago."""
        return self._emit("error", key, text)
