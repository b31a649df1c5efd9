"""`cst-ros run <node> [--ros-args ...]`: what `ros2 run cst_ros <node>` does."""

from __future__ import annotations

import importlib
import sys

# The one table of the package's executables: setup.py reads it (console scripts, so
# `ros2 run cst_ros <node>` finds them) and `cst-ros run` starts them.
NODES = {
    "simulator_node": "cst_ros.nodes.simulator_node:main",
    "mapper_node": "cst_ros.nodes.mapper_node:main",
    "transfer_node": "cst_ros.nodes.transfer_node:main",
    "fvi_node": "cst_ros.nodes.fvi_node:main",
    "bag_recorder": "cst_ros.bag.recorder:main",
    "bag_player": "cst_ros.bag.player:main",
}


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
    module, func = NODES[name].split(":")
    return getattr(importlib.import_module(module), func)([name] + rest)
