"""How a launch ends on an error: one line on stderr and exit code 1."""

from __future__ import annotations


class LaunchError(RuntimeError):
    """Ends the launch with one line on stderr and exit code 1."""


def one_line(exc: BaseException) -> str:
    """``exc`` as the one line the launch prints (its type only where the text needs it)."""
    text = " ".join(str(exc).split())
    if isinstance(exc, (LaunchError, RuntimeError, TimeoutError)) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
