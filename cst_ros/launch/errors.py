"""How a launch ends on an error: one line on stderr and exit code 1 (docs/cli.md)."""

from __future__ import annotations

from cst_ros.cli import CommandError, one_line

__all__ = ["LaunchError", "one_line"]


class LaunchError(CommandError):
    """Ends the launch with one line on stderr and exit code 1."""
