"""`cst-ros`: the project's command line (what ros2 run / launch / bag would do here)."""

import importlib
import sys
from collections.abc import Sequence

# subcommand -> (module with main(argv), one-line help); imported lazily so that
# `cst-ros table1` works without ROS installed.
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
    "bag": ("cst_ros.bag_cli", "info / play / record / recover / evaluate MCAP bags"),
    "policy": ("cst_ros.policy_cli", "export a learned policy of a recorded run / show a file"),
    "task": ("cst_ros.task_cli", "check a task against the contract / write a new one"),
}

USAGE = (
    "usage: cst-ros <command> [args...]\n\ncommands:\n"
    + "\n".join(f"  {name:<8} {text}" for name, (_, text) in COMMANDS.items())
    + "\n\n`cst-ros <command> --help` describes each command."
)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"cst-ros: unknown command {name!r}\n\n{USAGE}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return module.main(rest) or 0


if __name__ == "__main__":
    sys.exit(main())
