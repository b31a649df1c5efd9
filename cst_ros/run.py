"""`cst-ros run <node> [--ros-args ...]`: what `ros2 run cst_ros <node>` does."""

from __future__ import annotations

import importlib
import os
import sys

from cst_ros.cli import EXIT_OK, usage_error
from cst_ros.ros.network import NETWORKS, default_network, network_env

# The one table of the package's executables: setup.py reads it (console scripts, so
# `ros2 run cst_ros <node>` finds them) and `cst-ros run` starts them.
NODES = {
    "simulator_node": "cst_ros.nodes.simulator_node:main",
    "mapper_node": "cst_ros.nodes.mapper_node:main",
    "transfer_node": "cst_ros.nodes.transfer_node:main",
    "fvi_node": "cst_ros.nodes.fvi_node:main",
    "controller_node": "cst_ros.nodes.controller_node:main",
    "bag_recorder": "cst_ros.bag.recorder:main",
    "bag_player": "cst_ros.bag.player:main",
}


USAGE = (
    "usage: cst-ros run [--network loopback|subnet] <node> [--help] [--ros-args -r "
    "__ns:=/target --params-file FILE -p key:=value ...]"
)
HELP = (
    f"{USAGE}\n\n"
    "--network  loopback (default, or $CST_ROS_NETWORK): every DDS socket on 127.0.0.1;\n"
    "           subnet: every interface (nodes on several hosts)\n"
    "--help     after <node>: the node's usage and parameters (it does not start)\n\n"
    f"nodes: {', '.join(NODES)}"
)
PROG = "cst-ros run"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] in (["-h"], ["--help"]):
        print(HELP)
        return EXIT_OK
    try:
        network = default_network()
        if argv[:1] == ["--network"]:
            network, argv = argv[1], argv[2:]
        elif argv and argv[0].startswith("--network="):
            network, argv = argv[0].partition("=")[2], argv[1:]
        env = network_env(network)
    except IndexError:
        return usage_error(PROG, USAGE, f"--network: expected one of {', '.join(NETWORKS)}")
    except ValueError as exc:
        return usage_error(PROG, USAGE, str(exc))
    if not argv:
        return usage_error(PROG, USAGE, f"which node? one of {', '.join(NODES)}")
    name, rest = argv[0], argv[1:]
    if name not in NODES:
        return usage_error(
            PROG, USAGE, f"unknown node {name!r}; expected one of {', '.join(NODES)}"
        )
    # read by the middleware when the node starts, below (a node's --help starts nothing)
    for key in set(os.environ) - set(env):
        del os.environ[key]
    os.environ.update(env)
    module, func = NODES[name].split(":")
    return getattr(importlib.import_module(module), func)([name] + rest)
