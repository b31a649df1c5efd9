"""A run on several hosts: the launch of a host that joins a lead's run (``--join``).

The lead is an ordinary launch with ``--nodes`` (:mod:`cst_ros.launch.lead`); each other
host runs ``cst-ros launch EXPERIMENT --join --nodes ...``: :class:`Joiner` learns the
run from the lead's /cst_ros/experiment, checks that this host's experiment file is the
lead's (:func:`differences`), starts its part of the graph and ends when the lead ends.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import sys
from collections.abc import Callable, Iterable
from threading import Event

from cst_ros.core.config import ExperimentConfig
from cst_ros.launch.errors import LaunchError, one_line
from cst_ros.launch.graph import start_nodes
from cst_ros.launch.watch import GraphWatch, report_final_and_close, subscribe
from cst_ros.ros import messages as wire
from cst_ros.ros.supervisor import ProcessEnded, Supervisor


class Joiner:
    """The node of a launch that joined a lead's run from another host (``--join``): it
    learns the run from the lead's /cst_ros/experiment, tells its part and its end on
    /cst_ros/launch_status and sees the lead's end there; it reports its own counts on
    /cst_ros/sent like every process of the run."""

    def __init__(self, notify: Callable[[], None]):
        from cst_ros.ros.background import BackgroundNode

        self.notify = notify
        self.problems = []
        self.experiment = None  # the lead's latest /cst_ros/experiment
        self.leads = {}  # run id -> the latest status of a lead
        self.run_id = None
        self.reporter = None
        suffix = re.sub(r"\W", "_", f"{socket.gethostname()}_{os.getpid()}")
        self.background = BackgroundNode(f"_cst_launch_join_{suffix}", on_error=self._on_error)
        self.node = self.background.node
        self._graph = GraphWatch(self.node)
        self.status_pub = self.node.publish_on(wire.LAUNCH_STATUS)
        subscribe(self.node, wire.EXPERIMENT, self._on_experiment)
        subscribe(self.node, wire.LAUNCH_STATUS, self._on_status)

    def _on_error(self, exc):
        self.problems.append(f"the launch monitor failed: {exc}")
        self.notify()

    def _on_experiment(self, msg):
        data = wire.decode_experiment(msg)
        if self.run_id is None or data.get("run_id") == self.run_id:
            self.experiment = data
            self.notify()

    def _on_status(self, msg):
        status = wire.decode_launch_status(msg)
        if status["role"] == "lead":  # kept by run: it may come before this one adopts it
            self.leads[status["run_id"]] = status
            self.notify()

    @property
    def lead(self) -> dict | None:
        """The lead's latest status of the adopted run (None before one came)."""
        return self.leads.get(self.run_id)

    def adopt(self, run_id: str) -> None:
        """Take part in run ``run_id``: from now on this process reports its counts."""
        from cst_ros.ros.sent import SentReporter

        self.run_id = run_id
        self.reporter = SentReporter(self.node, run_id=run_id)

    def watch_lead(self) -> bool:
        """A problem if the lead's node has left the ROS graph (its host went away: DDS
        tells when the lease expires); looked at once a second."""
        if self.lead is None or not self._graph.gone([self.lead["launch"]]):
            return False
        self.problems.append(
            f"the lead {self.lead['launch']} left the ROS graph (its host is unreachable, "
            f"or it ended without a word)"
        )
        return True

    def lead_ended(self) -> bool:
        return self.lead is not None and self.lead["state"] != "running"

    def publish_status(self, state: str, reason: str = "", nodes: Iterable[str] = ()) -> None:
        self.status_pub.publish(
            wire.encode_launch_status(
                self.run_id or "", self.node.get_fully_qualified_name(), "join", state, reason,
                nodes,
            )
        )  # fmt: skip

    def close(self, prompt: bool = False) -> None:
        report_final_and_close(self.background, self.reporter, prompt)


def differences(config: ExperimentConfig, lead_parameters: dict) -> list[str]:
    """The parameters in which this host's experiment (its file, as loaded) differs from
    the lead's run; the run's samples and seed are the lead's."""
    overrides = {k: lead_parameters.get(k) for k in ("samples", "seed")}
    try:
        here = config.with_values(overrides).to_parameters()
    except ValueError as exc:
        return [f"the lead's samples or seed are refused here: {exc}"]
    here = json.loads(json.dumps(here))
    keys = sorted(set(here) | set(lead_parameters))
    return [
        f"{k}: here {here.get(k)!r}, the lead {lead_parameters.get(k)!r}"
        for k in keys
        if here.get(k) != lead_parameters.get(k)
    ]


def join(args: argparse.Namespace, config: ExperimentConfig, sup: Supervisor, stop: Event) -> int:
    """``--join``: run this host's nodes in the lead's run; the exit code."""
    joiner = Joiner(sup.notify)
    code, reason, lead_failed = 1, "stopped by an unexpected error", False
    try:
        print(
            f"cst-ros launch --join: waiting up to {args.wait:g} s for a lead's "
            f"{wire.EXPERIMENT.name} on ROS_DOMAIN_ID {sup.domain_id}",
            flush=True,
        )
        sup.wait_until(
            lambda: stop.is_set() or joiner.problems or joiner.experiment,
            timeout=args.wait,
            what=f"a lead's {wire.EXPERIMENT.name} (is `cst-ros launch` running on the lead "
            f"host, with the same --domain-id and --network subnet on both?)",
        )
        if stop.is_set():
            code, reason = 130, "interrupted"
            print("cst-ros launch: interrupted while waiting for the lead", file=sys.stderr)
            return code
        if joiner.problems:
            raise LaunchError(joiner.problems[0])
        experiment = joiner.experiment
        run_id, params = experiment["run_id"], experiment["parameters"]
        differ = differences(config, params)
        if differ:
            raise LaunchError(
                f"{args.experiment} on this host differs from the lead's run: {differ[0]}"
                + (f" (+{len(differ) - 1} more)" if len(differ) > 1 else "")
            )
        joiner.adopt(run_id)
        joiner.publish_status("running", nodes=args.nodes)
        print(
            f"cst-ros launch --join: run {run_id} (n={params['samples']}, "
            f"seed={params['seed']}); starting {', '.join(args.nodes)}",
            flush=True,
        )
        # the lead opens the gate once every node is up
        start_nodes(sup, args, params["samples"], params["seed"], run_id, gated=True)
        sup.wait_until(
            lambda: stop.is_set() or joiner.problems or joiner.lead_ended() or joiner.watch_lead(),
            timeout=args.timeout,
            what="the lead's end of the run",
        )
        if stop.is_set():
            code, reason = 130, "interrupted"
            print("cst-ros launch: interrupted, stopping the nodes", file=sys.stderr)
        elif joiner.problems:
            raise LaunchError(joiner.problems[0])
        elif joiner.lead["state"] == "failed":
            lead_failed = True
            raise LaunchError(f"the lead ended the run: {joiner.lead['reason']}")
        else:
            code = 0
            print("cst-ros launch --join: the lead finished the run; stopping", flush=True)
    except (LaunchError, TimeoutError) as exc:
        reason = one_line(exc)
    except ProcessEnded as exc:
        reason = f"{exc} during the run"
    finally:
        if code == 1:
            print(f"cst-ros launch: error: {reason}", file=sys.stderr, flush=True)
        died = any(p.poll() is not None for p in sup.processes.values())
        if joiner.run_id is not None and joiner.background.context.ok() and code:
            joiner.publish_status("failed", reason, args.nodes)  # the lead ends at once
        sup.stop(prompt=died or lead_failed)
        if joiner.run_id is not None and joiner.background.context.ok() and not code:
            joiner.publish_status("done", "", args.nodes)
        joiner.close(prompt=died or lead_failed)
        sup.close()
    return code
