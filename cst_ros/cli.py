"""`cst-ros`: the project's command line (what ros2 run / launch / bag would do here).

Every verb follows one convention, ros2cli's (docs/cli.md): a failure is one line
``cst-ros <verb>[ <sub>]: error: <reason>`` on stderr and exit code 1; a wrong command line
is argparse's usage and ``<prog>: error: ...`` with exit code 2; Ctrl-C exits 130 without a
traceback; ``--help`` prints and exits 0, starting nothing.  :func:`command` (a verb's
``main``) and :func:`run_command` apply it; :class:`CommandError` is how a verb fails.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import os
import sys
from collections.abc import Callable, Sequence

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130

# subcommand -> (module with main(argv), one-line help); imported lazily so that
# `cst-ros table1` works without ROS installed.  A verb with sub-commands names them all in
# its help (test/test_cli.py checks it against the module's SUBCOMMANDS).
COMMANDS = {
    "table1": ("cst_ros.table1", "reproduce the paper's Table 1 offline (no ROS needed)"),
    "speedup": (
        "cst_ros.speedup",
        "the paper's speed-up experiment: time to a near-optimal policy",
    ),
    "launch": (
        "cst_ros.launch.main",
        "run the whole pipeline as node processes (like ros2 launch)",
    ),
    "run": ("cst_ros.run", "run one node, like `ros2 run cst_ros <node> [--ros-args ...]`"),
    "bag": (
        "cst_ros.bag_cli",
        "MCAP bags: info / check / play / record / recover / evaluate / plot",
    ),
    "policy": ("cst_ros.policy_cli", "learned policies as files: export (from a bag) / show"),
    "task": ("cst_ros.task_cli", "tasks: check (against the contract) / new (a template)"),
}

USAGE = (
    "usage: cst-ros <command> [args...]\n\ncommands:\n"
    + "\n".join(f"  {name:<8} {text}" for name, (_, text) in COMMANDS.items())
    + "\n\n`cst-ros <command> --help` describes each command; errors and exit codes: "
    "docs/cli.md."
)


class CommandError(RuntimeError):
    """A verb's failure: ``<prog>: error: <text>`` on stderr and exit code 1.

    A RuntimeError, so that ros2cli's ``cli.main`` (which turns a verb's RuntimeError into
    its message and exit code 1) reports it the same way."""


def one_line(exc: BaseException | str) -> str:
    """``exc`` as one line: its text, with its type where the text alone would not say
    what happened (an OSError, a ValueError; not a CommandError or a RuntimeError)."""
    if isinstance(exc, str):
        return " ".join(exc.split())
    text = " ".join(str(exc).split())
    if isinstance(exc, (RuntimeError, TimeoutError)) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def fail(prog: str, reason: BaseException | str) -> int:
    """Print ``<prog>: error: <reason>`` (one line) on stderr; return ``EXIT_ERROR``."""
    print(f"{prog}: error: {one_line(reason)}", file=sys.stderr, flush=True)
    return EXIT_ERROR


def usage_error(prog: str, usage: str, reason: str) -> int:
    """A wrong command line found outside argparse, reported as argparse does: the usage,
    then ``<prog>: error: <reason>``, on stderr; returns ``EXIT_USAGE``."""
    print(f"{usage}\n{prog}: error: {one_line(reason)}", file=sys.stderr, flush=True)
    return EXIT_USAGE


def positive_count(text: str) -> int:
    """argparse ``type``: an integer >= 1 (else a usage error, exit code 2)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def run_command(
    prog: str, body: Callable[[], int | None], said: tuple[type[Exception], ...] = ()
) -> int:
    """Run a verb's ``body()`` under the convention; its exit code.

    ``CommandError`` and any other RuntimeError or OSError: one line, 1; KeyboardInterrupt
    (Ctrl-C): ``<prog>: interrupted``, 130; a reader that left the pipe (``| head``): 0.
    ``said``: further exception types whose text is the whole message for the user (a
    verb whose library raises ValueError naming the bad input), one line as it is, 1.
    argparse's SystemExit (2 after a usage error, 0 after ``--help``) passes through; any
    other exception is a bug and keeps its traceback.
    """
    try:
        return body() or EXIT_OK
    except BrokenPipeError:
        sys.stdout = open(os.devnull, "w")  # the interpreter flushes stdout at exit
        return EXIT_OK
    except (RuntimeError, OSError) as exc:
        return fail(prog, exc)
    except said as exc:
        return fail(prog, " ".join(str(exc).split()) or type(exc).__name__)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED


def command(prog: str) -> Callable[[Callable[..., int | None]], Callable[..., int]]:
    """Decorate a verb's ``main(argv)`` with :func:`run_command` under the name ``prog``
    (``"cst-ros table1"``), so that a direct call (``python -m``, a test) follows the
    convention as ``cst-ros`` does."""

    def wrap(main: Callable[..., int | None]) -> Callable[..., int]:
        @functools.wraps(main)
        def verb(*args, **kwargs) -> int:
            return run_command(prog, lambda: main(*args, **kwargs))

        return verb

    return wrap


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return EXIT_OK
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        return usage_error(
            "cst-ros", USAGE, f"unknown command {name!r}; expected one of {', '.join(COMMANDS)}"
        )
    # also around the import: a Ctrl-C while a verb's heavy modules load is no traceback
    return run_command(
        f"cst-ros {name}", lambda: importlib.import_module(COMMANDS[name][0]).main(rest)
    )


if __name__ == "__main__":
    sys.exit(main())
