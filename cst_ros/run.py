"""`cst-ros run <node> [--ros-args ...]`: what `ros2 run cst_ros <node>` does."""

from __future__ import annotations

import importlib
import sys

NODES = (
    "simulator_node",
    "mapper_node",
    "transfer_node",
    "fvi_node",
    "bag_recorder",
    "bag_player",
)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(
            "usage: cst-ros run <node> [--ros-args -r __ns:=/target --params-file FILE "
            "-p key:=value ...]\n\nnodes: " + ", ".join(NODES)
        )
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in NODES:
        print(
            f"cst-ros run: unknown node {name!r}; expected one of {', '.join(NODES)}",
            file=sys.stderr,
        )
        return 2
    module = importlib.import_module(f"cst_ros.nodes.{name}")
    return module.main([name] + rest)
