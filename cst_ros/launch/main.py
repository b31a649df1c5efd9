"""`cst-ros launch`'s entry point: the arguments and inputs checked, then the lead's run
(:mod:`cst_ros.launch.lead`) or a joined host's part (:mod:`cst_ros.launch.hosts`), then
the report (:mod:`cst_ros.launch.report`)."""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
import uuid
from typing import TYPE_CHECKING

from cst_ros.cli import command, fail
from cst_ros.launch import report
from cst_ros.launch.args import parse_args
from cst_ros.launch.console import RunLog
from cst_ros.launch.errors import LaunchError, one_line
from cst_ros.launch.hosts import join
from cst_ros.launch.inputs import check_domain, check_inputs
from cst_ros.launch.lead import (
    remote_nodes,
    start_graph,
    stop_lead,
    wait_for_drive,
    wait_for_results,
)
from cst_ros.ros.early_signals import stop_on_signals
from cst_ros.ros.network import PROFILE_ENV, network_env
from cst_ros.ros.supervisor import Supervisor

if TYPE_CHECKING:
    from cst_ros.core.config import ExperimentConfig

PROG = "cst-ros launch"


@command(PROG)
def main(argv: list[str] | None = None) -> int:
    """`cst-ros launch ARGV`; the exit code (0, 1 on an error, 130 when interrupted)."""
    # the launch sets the run's ROS_* and DDS profile variables for its own monitor node;
    # a caller in the same process (tests, tools) gets its environment back
    saved = dict(os.environ)
    try:
        return _main(argv)
    finally:
        os.environ.clear()
        os.environ.update(saved)


def _main(argv: list[str] | None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    # Checked here, before any process starts (each node checks them again as it declares
    # them): a bad file, key, value, domain or size is one line in well under a second,
    # not a refusal after every process has started
    try:
        config = check_inputs(args)
    except LaunchError as exc:
        return fail(PROG, exc)
    env_domain = os.environ.get("ROS_DOMAIN_ID")
    if args.distributed and args.domain_id is None and not env_domain:
        return fail(
            PROG,
            "a run on several hosts needs one domain: give the same --domain-id (or "
            "ROS_DOMAIN_ID) on every host",
        )
    # a joiner shares the lead's domain by design
    problem = None if args.join else check_domain(args, int(env_domain) if env_domain else None)
    if problem:
        return fail(PROG, problem)
    record = not args.no_record
    name = args.name or time.strftime(
        f"{os.path.splitext(os.path.basename(args.experiment))[0]}_%Y_%m_%d-%H_%M_%S"
    )
    log = RunLog(
        os.path.abspath(os.path.join("runs", name, "logs")),
        verbose=args.verbose,
        console=open(os.devnull, "w") if args.quiet else sys.stdout,
    )
    try:
        return _run(args, config, log, record, name)
    finally:
        log.close()


def drive_timeout(args: argparse.Namespace, config: ExperimentConfig) -> float:
    """How long the lead waits for the drive [s]: its two legs at the target's rate (an
    episodic task's whole episodes), and a minute for the resets and the report."""
    from cst_ros.core.closed_loop import leg_steps
    from cst_ros.core.tasks import make_system

    target = make_system(**config.target.system)
    return 2 * leg_steps(target, args.drive, args.drive_steps) * target.dt + 60.0


def _run(args, config, log, record, name) -> int:
    n, seed = config.samples, config.seed
    sup = Supervisor(
        domain_id=args.domain_id,
        output=log,
        env=network_env(args.network),
        discovery_range=None,  # network_env's
    )
    bag = os.path.abspath(os.path.join("runs", name, f"{name}.mcap"))
    run_id = f"run-{uuid.uuid4().hex[:12]}"  # "run-": a YAML string whatever the digits
    # this process's monitor node must join the same isolated domain
    os.environ.update({k: v for k, v in sup.env.items() if k.startswith("ROS_")})
    os.environ.pop(PROFILE_ENV, None)
    if PROFILE_ENV in sup.env:
        os.environ[PROFILE_ENV] = sup.env[PROFILE_ENV]
    here = f", here: {', '.join(args.nodes)}" if args.distributed else ""
    if args.join:
        print(
            f"cst-ros launch {args.experiment} --join: ROS_DOMAIN_ID={sup.domain_id}, "
            f"network {args.network}{here}",
            flush=True,
        )
        with stop_on_signals(lambda _signum: sup.notify()) as stop:
            return join(args, config, sup, stop)
    print(
        f"cst-ros launch {args.experiment}: ROS_DOMAIN_ID={sup.domain_id}, "
        f"network {args.network}, n={n}, seed={seed}, "
        f"run id {run_id}{here}",
        flush=True,
    )
    t0 = time.perf_counter()
    holder = []
    code, reason = 1, "did not start"
    if record and os.path.exists(bag):
        return fail(PROG, f"{bag} exists; choose another --name")
    started = threading.Event()

    def on_signal(_signum):
        if not started.is_set():
            raise KeyboardInterrupt  # interrupts the start-up wherever it waits
        sup.notify()

    # the one shutdown path (cst_ros.ros.early_signals); the old handlers come back after
    with stop_on_signals(on_signal) as stop:
        try:
            try:
                monitor = start_graph(args, config, sup, record, bag, run_id, holder, log.say)
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # noqa: BLE001 - a node died, a start failed: one line
                reason = one_line(exc)
                return fail(PROG, reason)
            started.set()
            code, reason = wait_for_results(sup, monitor, stop, args.timeout, remote_nodes(args))
            if code == 0 and args.drives:
                code, reason = wait_for_drive(sup, monitor, stop, drive_timeout(args, config))
            if code == 130:
                print("cst-ros launch: interrupted, stopping the nodes", file=sys.stderr)
            elif code:
                fail(PROG, reason)
        except KeyboardInterrupt:
            print(
                "cst-ros launch: interrupted while starting, stopping the nodes", file=sys.stderr
            )
            code, reason = 130, "interrupted while starting"
        finally:
            started.set()  # a second Ctrl-C while stopping must not raise in the middle of it
            stop_lead(args, sup, holder, code, reason)
    monitor = holder[0] if holder else None
    if code == 0 and monitor is not None and monitor.foreign:
        # another run's message came after this run's last result (or during the stop):
        # refused all the same, the verdict does not depend on which came first
        print(f"cst-ros launch: error: {monitor.foreign[0]}", file=sys.stderr)
        code = 1
    complete = monitor is not None and code == 0
    # the results first (the JSON is small): a bag that then fails its check, or a full
    # disk, does not take complete results with it
    if (
        complete
        and args.json
        and not report.write_json(args.json, monitor, args.experiment, n, seed, run_id)
    ):
        code = 1
    if complete:
        print(
            report.format_results(monitor.results, monitor.diagnostics, args.experiment, n, seed)
        )
        if monitor.drive is not None:
            print(report.closed_loop_line(monitor.drive))
        print(
            f"\npipeline wall time: {time.perf_counter() - t0:.1f} s "
            f"({len(args.graph)} node processes, all stopped)"
        )
    if record and os.path.exists(bag):
        if not report.check_bag(bag, run_id, args.allow_loss) and code == 0:
            code = fail(PROG, "the bag is not proven complete (--allow-loss to accept that)")
        elif complete:
            # the package.module:Class kinds the user's own experiment names may be imported
            # wherever this run's bag is read for them: --plot here, and evaluate with the
            # same file (a bag from elsewhere still needs --allow-kind)
            own = report.own_kinds(config)
            also = f" --params {os.path.relpath(args.params_file)}" if own else ""
            print(f"bag: {bag}  (cst-ros bag info / evaluate {os.path.relpath(bag)}{also})")
            if args.plot:
                report.plot(bag, allow=own)
    return code
