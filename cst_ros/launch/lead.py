"""The lead's run (a launch without ``--join``): start the recorder, the monitor and the
nodes, open the start gate, wait for the results (and the drive), and stop in order."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from threading import Event

from cst_ros.core.config import ExperimentConfig
from cst_ros.launch.graph import DRIVE_TOPIC, GRAPH, GRAPH_ARMS, RECORDER, node_name, start_nodes
from cst_ros.launch.monitor import Monitor
from cst_ros.ros import messages as wire
from cst_ros.ros.supervisor import ProcessEnded, Supervisor


def start_graph(
    args: argparse.Namespace,
    config: ExperimentConfig,
    sup: Supervisor,
    record: bool,
    bag: str,
    run_id: str,
    holder: list,
    say: Callable[[str], None] = print,
) -> Monitor:
    """Start the recorder (if ``record``), the monitor and every node of the run of
    ``config`` (the experiment file with --samples/--seed); the monitor goes into
    ``holder`` as soon as it exists, so that the caller closes it whatever fails after."""
    if record:
        sup.start(
            RECORDER,
            [
                sys.executable,
                "-m",
                "cst_ros.bag.recorder",
                "--ros-args",
                "-p",
                f"output:={bag}",
            ],
        )
        sup.wait_for_graph(nodes=["/bag_recorder"], timeout=30)
        say(f"recording to {os.path.relpath(bag)}")
    reporters = ["/_cst_launch_monitor"] + [
        node_name(ns, node) for _, _, ns, node, _ in args.graph
    ]
    # the run's parameters for bag evaluate, and the nodes whose counts the bag must hold
    experiment = wire.encode_experiment(
        args.params_file, config.to_parameters(), run_id, reporters
    )
    monitor = Monitor(experiment, run_id, notify=sup.notify, say=say)
    holder.append(monitor)

    def monitor_problem():
        # a message the monitor could not handle, or a joined launch that failed
        return monitor.problems[0] if monitor.problems else None

    def abort():
        ended = sup.ended() or (sup.frozen() or (None, None))[1]
        if not ended:
            return monitor_problem()
        return f"{ended} {'during the run' if monitor.run_begun else 'while starting'}"

    # several hosts: the other hosts' nodes wait for the gate too, so that nothing is sent
    # before every node of the run is up
    gated = record or args.distributed
    if args.distributed:
        monitor.publish_status("running", nodes=args.nodes)
    start_nodes(sup, args, config.samples, config.seed, run_id, gated)
    here = [p for p, *_ in args.graph if p in args.nodes]
    say(f"started {len(here)} node processes: {', '.join(here)}")
    if not gated:
        return monitor
    everyone = reporters[1:]
    if args.distributed:
        print(
            f"cst-ros launch: waiting up to {args.wait:g} s for the nodes of the other hosts "
            f"({', '.join(p for p, *_ in GRAPH if p not in args.nodes)}: `cst-ros launch "
            f"{args.experiment} --join --domain-id {sup.domain_id} --nodes ...` there)",
            flush=True,
        )
    sup.wait_for_graph(
        nodes=everyone, timeout=args.wait if args.distributed else 60, abort=monitor_problem
    )
    if record:
        # the recorder discovers topics some time after they appear (DDS discovery, up to
        # seconds here): start the work only once it subscribed to all of them, so the
        # bag holds the run's volatile traffic (RPC requests/replies) too
        missing = monitor.wait_recorded(timeout=30, abort=abort, nodes=everyone)
        if missing:
            print(
                f"cst-ros launch: the recorder is not subscribed to {missing} yet; "
                f"their first messages may be missing from the bag",
                file=sys.stderr,
            )
    # ... and every publisher has matched every reader (discovery is per direction)
    unmatched = monitor.wait_matched(everyone, timeout=30, abort=abort)
    if unmatched:
        print(
            f"cst-ros launch: after 30 s these publishers still have not matched every "
            f"subscriber: {unmatched[:5]}; their messages may be missing"
            + (" from the bag" if record else ""),
            file=sys.stderr,
        )
    say("every node is up and matched: the run starts")
    started_ns = time.time_ns()
    monitor.start_run(abort=abort)
    monitor.publish_gate(started_ns)
    return monitor


def wait_for_results(
    sup: Supervisor, monitor: Monitor, stop: Event, timeout: float, remote: list[str]
) -> tuple[int, str]:
    """Wait for the three arms' results; (exit code 0, 1 or 130, the error line or '').
    ``remote``: the nodes on other hosts, watched in the graph."""
    return _wait_for(
        sup,
        monitor,
        stop,
        timeout,
        lambda: monitor.watch_graph(remote) or all(k in monitor.results for k in GRAPH_ARMS),
        "the run",
        lambda: f"timed out after {timeout:g} s; have results {sorted(monitor.results)}",
    )


def wait_for_drive(
    sup: Supervisor, monitor: Monitor, stop: Event, timeout: float
) -> tuple[int, str]:
    """After the arms: wait for the controller's drive; (exit code, error line or '')."""
    return _wait_for(
        sup,
        monitor,
        stop,
        timeout,
        lambda: monitor.drive is not None,
        "the drive",
        lambda: f"no closed-loop drive after {timeout:g} s ({DRIVE_TOPIC})",
    )


def _wait_for(
    sup: Supervisor,
    monitor: Monitor,
    stop: Event,
    timeout: float,
    done: Callable[[], bool],
    during: str,
    timed_out: Callable[[], str],
) -> tuple[int, str]:
    """Until ``done()``, a stop, a problem of the monitor or a process's end; (exit code
    0, 1 or 130, the error line or '')."""
    try:
        sup.wait_until(
            lambda: stop.is_set() or monitor.problems or done(),
            timeout=timeout,
            what=during,
        )
    except ProcessEnded as exc:
        return 1, f"{exc} during {during}"
    except TimeoutError:
        return 1, timed_out()
    if stop.is_set():
        return 130, "interrupted"
    if monitor.problems:
        return 1, monitor.problems[0]
    return 0, ""


def remote_nodes(args: argparse.Namespace) -> list[str]:
    """The graph's nodes that run on other hosts (``--nodes``)."""
    return [node_name(ns, n) for proc, _, ns, n, _ in GRAPH if proc not in args.nodes]


def stop_lead(
    args: argparse.Namespace, sup: Supervisor, holder: list, code: int, reason: str
) -> None:
    """The lead's end: the nodes first, then the monitor's final report, then the
    recorder, which records the nodes' and the monitor's final /cst_ros/sent counts.

    A process that died never acknowledges what was sent to it, so waiting for its
    acknowledgements would only delay the end: then the prompt stop (SIGTERM). With
    several hosts the joined launches are told the end first and their nodes' final
    counts awaited (up to 15 s) before the recorder stops."""
    monitor = holder[0] if holder else None
    died = any(p.poll() is not None for p in sup.processes.values())
    if monitor is not None and args.distributed and monitor.context_ok():
        monitor.publish_status("done" if code == 0 else "failed", reason, args.nodes)
    sup.stop([proc for proc, *_ in args.graph if proc in sup.processes], prompt=died)
    if monitor is not None and args.distributed and monitor.context_ok():
        remote = remote_nodes(args) + [
            name for name, st in monitor.joined.items() if st["state"] != "failed"
        ]
        missing = monitor.wait_final(remote, timeout=15.0 if code == 0 else 3.0)
        if missing:
            print(
                f"cst-ros launch: no final counts from {', '.join(missing)} on the other "
                f"hosts (the bag cannot prove them complete)",
                file=sys.stderr,
            )
    if monitor is not None:
        monitor.close(prompt=died)
    sup.close()
