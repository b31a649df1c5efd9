"""The node table of a launch: which processes run, in which namespace, with which mode.

`cst-ros launch`, the ros2 launch file (launch/cst_ros.launch.py), the benches and the
bag tools read it. Importing it needs only the standard library: the ros2 launch file
imports it in ros2cli's own Python. The launched names of the graph's topics
(``RESULTS``, ``PROGRESS``, ``DIAGNOSTICS``, ``DRIVE_TOPIC``) come from the wire table
(:mod:`cst_ros.ros.messages`, which imports rclpy) and are computed on first use.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import argparse

    from cst_ros.ros.supervisor import Supervisor

# (process name, module, namespace, node name, extra parameters)
GRAPH = [
    ("source_simulator", "simulator_node", "/source", "simulator", {"role": "source"}),
    ("target_simulator", "simulator_node", "/target", "simulator", {"role": "target"}),
    ("mapper", "mapper_node", "/", "mapper", {}),
    ("source_fvi", "fvi_node", "/source", "fvi", {"mode": "source"}),
    ("transfer", "transfer_node", "/", "transfer", {}),
    ("fvi_transfer", "fvi_node", "/target", "fvi_transfer", {"mode": "transfer"}),
    ("fvi_no_transfer", "fvi_node", "/target", "fvi_no_transfer", {"mode": "no_transfer"}),
    ("fvi_uniform", "fvi_node", "/target", "fvi_uniform", {"mode": "uniform"}),
]
# started with --drive only: drives the target's live system with the best policy
CONTROLLER = ("controller", "controller_node", "/target", "controller", {"role": "target"})
LAUNCHABLE = [*GRAPH, CONTROLLER]  # every process a launch may start (msg_docs' names)
RECORDER = "bag_recorder"  # the recorder's process name

# The target arms that are FVI nodes of the graph: cst_ros.core.experiment.ARMS without
# "guarded", which in the graph is fvi_transfer with guard.enabled (core is not imported
# here: it needs scipy, which ros2cli's Python lacks)
GRAPH_ARMS = tuple(
    params["mode"]
    for _, module, _, _, params in GRAPH
    if module == "fvi_node" and params["mode"] != "source"
)
# With recording, these wait for the recorder: their ~/publish_transitions or ~/run starts
# them (fvi_transfer needs pi_tr, which comes only after the gate)
GATED = tuple(
    proc
    for proc, module, _, _, params in GRAPH
    if module == "simulator_node" or params.get("mode") in ("source", "no_transfer", "uniform")
)
# --nodes: a host's part of the graph, by process name or by one of these groups
GROUPS = {
    "simulators": ("source_simulator", "target_simulator"),
    "models": ("mapper", "transfer"),
    "learners": ("source_fvi", "fvi_transfer", "fvi_no_transfer", "fvi_uniform"),
}


def parse_nodes(text: str) -> list[str]:
    """The processes of ``--nodes`` (comma-separated names or groups), in GRAPH order."""
    names = [proc for proc, *_ in GRAPH]
    chosen = set()
    for item in (t.strip() for t in text.split(",")):
        if item in GROUPS:
            chosen.update(GROUPS[item])
        elif item in names:
            chosen.add(item)
        else:
            raise ValueError(
                f"--nodes: unknown process {item!r}; choose from {', '.join(names)} or the "
                f"groups {', '.join(GROUPS)}"
            )
    return [n for n in names if n in chosen]


def node_command(
    module: str, namespace: str, name: str, params_file: str, params: dict
) -> list[str]:
    """The command line of one node: what `ros2 run cst_ros <module> --ros-args ...` runs."""
    cmd = [
        sys.executable,
        "-m",
        f"cst_ros.nodes.{module}",
        "--ros-args",
        "-r",
        f"__ns:={namespace}",
        "-r",
        f"__node:={name}",
        "--params-file",
        params_file,
    ]
    for k, v in params.items():
        cmd += ["-p", f"{k}:={v}"]
    return cmd


def start_nodes(
    sup: Supervisor, args: argparse.Namespace, n: int, seed: int, run_id: str, gated: bool
) -> None:
    """Start this host's processes of ``args.graph`` (``args.nodes``); ``gated``: those of
    GATED wait for their start service (``autostart:=false``)."""
    for proc, module, ns, node, extra in args.graph:
        if proc not in args.nodes:
            continue
        if module == "controller_node":
            extra = {
                **extra,
                "drive_seconds": float(args.drive),
                "drive_steps": int(args.drive_steps),
            }
        if gated and proc in GATED:
            extra = {**extra, "autostart": False}
        if module == "fvi_node" and extra["mode"] != "source":
            extra = {**extra, "model": args.model}
        params = {**extra, "samples": n, "seed": seed, "run_id": run_id}
        sup.start(proc, node_command(module, ns, node, args.params_file, params))


def node_name(namespace: str, node: str) -> str:
    """The fully qualified name of a graph node (``/target`` + ``fvi_uniform``)."""
    return f"{namespace.rstrip('/')}/{node}"


def _fvi_topics(private_name: str) -> dict:
    """mode -> the launched name of an FVI node's ``~/...`` topic."""
    from cst_ros.ros import messages as wire

    return {
        params["mode"]: wire.resolve(private_name, ns, name)
        for _, module, ns, name, params in GRAPH
        if module == "fvi_node"
    }


def _launched_topics() -> dict:
    from cst_ros.ros import messages as wire

    return {
        # mode -> the FVI node's result topic, and its per-round progress (the launch's
        # progress lines)
        "RESULTS": _fvi_topics(wire.RESULT.name),
        "PROGRESS": _fvi_topics(wire.PROGRESS.name),
        "DIAGNOSTICS": {
            "chi": wire.launched_names(wire.CHI_DIAGNOSTICS, GRAPH)[0],
            "pi_tr": wire.launched_names(wire.PI_TR_DIAGNOSTICS, GRAPH)[0],
        },
        "DRIVE_TOPIC": wire.resolve(wire.DRIVE.name, CONTROLLER[2], CONTROLLER[3]),
    }


def __getattr__(name: str) -> object:
    # PEP 562: RESULTS, PROGRESS, DIAGNOSTICS and DRIVE_TOPIC are built from the wire table (rclpy)
    # on first use, so that GRAPH alone costs no rclpy import
    if name in ("RESULTS", "PROGRESS", "DIAGNOSTICS", "DRIVE_TOPIC"):
        globals().update(_launched_topics())
        return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
