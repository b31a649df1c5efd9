"""`cst-ros launch`: the whole transfer pipeline as separate node processes.

Starts, on an isolated ROS domain (discovery limited to this host):
  /source/simulator   /source/fvi (mode source: pi1*)
  /target/simulator   /target/fvi_transfer   /target/fvi_no_transfer   /target/fvi_uniform
  /mapper             /transfer
then waits for source FVI -> chi -> pi_tr -> target FVI of the three arms (transfer,
random-policy roll-outs, uniform states), prints the result table with the rounds and
seconds to a near-optimal policy and the speed-ups, and stops every process (also on
Ctrl-C).

On several hosts (--network subnet, one --domain-id): `--nodes LIST` runs a part of the
graph and leads the run (recorder, results); `--join --nodes LIST` on each other host
runs its part in the lead's run. See docs/networking.md, "Several hosts".
"""

from __future__ import annotations

import argparse
import os

from cst_ros.core.config import config_path, experiment_names
from cst_ros.launch.graph import CONTROLLER, GRAPH, GROUPS, parse_nodes
from cst_ros.ros.network import NETWORKS, default_network


def parse_args(argv: list[str]) -> argparse.Namespace:
    """The launch's command line, checked; ``--help`` prints this module's docstring."""
    p = argparse.ArgumentParser(
        prog="cst-ros launch",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "experiment",
        nargs="?",
        default="mass_spring",
        help=f"an experiment under config/ ({', '.join(experiment_names())}) or the path of "
        "an experiment file (default mass_spring)",
    )
    p.add_argument("--samples", type=int, help="n target samples (default: the file's 'samples')")
    p.add_argument("--seed", type=int, help="seed (default: the file's 'seed')")
    p.add_argument(
        "--domain-id",
        type=int,
        help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID if set, else a free random one)",
    )
    p.add_argument(
        "--share-domain",
        action="store_true",
        help="run even if the domain already has participants on this host "
        "(default: refuse, another run's messages would mix with this one's)",
    )
    p.add_argument(
        "--network",
        choices=NETWORKS,
        default=None,
        help="loopback (default, or $CST_ROS_NETWORK): every DDS socket on 127.0.0.1; "
        "subnet: every interface, as ROS 2 does by default (for several hosts)",
    )
    p.add_argument("--timeout", type=float, default=300.0, help="give up after this many seconds")
    p.add_argument("--json", metavar="PATH", help="write the results as JSON")
    p.add_argument(
        "--name",
        help="run name: the bag is runs/<name>/<name>.mcap (default <experiment>_<date>-<time>)",
    )
    p.add_argument("--no-record", action="store_true", help="do not record a bag")
    p.add_argument(
        "--model",
        choices=("simulator", "learned"),
        default="simulator",
        help="what the target FVI nodes plan on: the simulator's model RPC (default) or a "
        "model learned from the target's transitions (the policies are still evaluated "
        "on the simulator); on several hosts give the same on every host",
    )
    p.add_argument(
        "--allow-loss",
        action="store_true",
        help="exit 0 even if the bag is not proven complete (lost messages)",
    )
    p.add_argument(
        "--drive",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="after the target arms end, drive the target's live system this long per leg "
        "(pi_tr, then the best policy), both legs from the same reset state drawn from the "
        "seed; an episodic task drives one whole episode per leg (controller_node; prints a "
        "'closed loop:' line)",
    )
    p.add_argument(
        "--drive-steps",
        type=int,
        default=0,
        metavar="N",
        help="as --drive, N control steps per leg",
    )
    p.add_argument(
        "--plot",
        action="store_true",
        help="after the run, draw the bag's pictures next to it (`cst-ros bag plot`)",
    )
    shown = p.add_mutually_exclusive_group()
    shown.add_argument(
        "--verbose",
        action="store_true",
        help="echo every line of every node (by default: the launch's progress, one line "
        "per stage and per Algorithm 4 round, and the nodes' warnings and errors; their "
        "full logs are in runs/<name>/logs/ either way)",
    )
    shown.add_argument(
        "--quiet", action="store_true", help="echo no line of the nodes, not even errors"
    )
    hosts = p.add_argument_group(
        "several hosts",
        "one `cst-ros launch` per host, all with the same experiment, --domain-id and "
        "--network subnet: the lead (without --join) runs its --nodes, the recorder and the "
        "monitor; each other host runs `--join --nodes ...`. See docs/networking.md, "
        "'Several hosts'.",
    )
    hosts.add_argument(
        "--nodes",
        metavar="LIST",
        help="comma-separated processes to run on this host, or the groups "
        + ", ".join(f"{g} ({'+'.join(m)})" for g, m in GROUPS.items())
        + " (default: all)",
    )
    hosts.add_argument(
        "--join",
        action="store_true",
        help="join the run that a lead `cst-ros launch` on another host leads: take its "
        "run id, samples and seed, run --nodes here, end when it ends",
    )
    hosts.add_argument(
        "--wait",
        type=float,
        default=120.0,
        metavar="S",
        help="seconds the lead waits for the other hosts' nodes, a joiner for the lead "
        "(default 120)",
    )
    a = p.parse_args(argv)
    try:
        a.nodes = parse_nodes(a.nodes) if a.nodes else [proc for proc, *_ in GRAPH]
    except ValueError as exc:
        p.error(str(exc))
    if a.join and len(a.nodes) == len(GRAPH):
        p.error("--join needs --nodes: the part of the graph this host runs")
    if a.wait <= 0:
        p.error("--wait must be > 0")
    a.distributed = a.join or len(a.nodes) < len(GRAPH)
    if a.network is None:
        try:
            a.network = default_network()
        except ValueError as exc:
            p.error(str(exc))
    if a.samples is not None and a.samples < 1:
        p.error("--samples must be >= 1")
    if not 0 <= a.drive <= 3600:
        p.error("--drive must be in [0, 3600] seconds")
    if not 0 <= a.drive_steps <= 10**6:
        p.error("--drive-steps must be in [0, 10^6]")
    if a.drive and a.drive_steps:
        p.error("--drive and --drive-steps: give one of them")
    if a.plot and a.no_record:
        p.error("--plot draws the bag: it needs recording (drop --no-record)")
    a.drives = bool(a.drive or a.drive_steps)
    if a.drives and a.distributed:
        p.error("--drive runs on one host only (the controller would need the lead's graph)")
    a.graph = [*GRAPH, CONTROLLER] if a.drives else list(GRAPH)
    if a.drives:
        a.nodes = [*a.nodes, CONTROLLER[0]]
    if a.seed is not None and not 0 <= a.seed < 2**31:
        p.error("--seed must be in [0, 2^31)")
    if a.domain_id is not None and not 0 <= a.domain_id <= 232:
        p.error("--domain-id must be in [0, 232]")
    try:
        a.params_file = os.path.abspath(config_path(a.experiment))
    except ValueError as exc:
        p.error(str(exc))
    return a
