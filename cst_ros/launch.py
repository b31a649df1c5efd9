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
runs its part in the lead's run. See README, "Several hosts".
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import threading
import time

# Only the standard library, cst_ros.core.config (PyYAML) and the wire protocol (numpy and
# the message packages) at import time: the ros2 launch file imports GRAPH from here in
# ros2cli's own Python, which has no scipy.
from cst_ros.core.config import config_path, experiment_names
from cst_ros.ros import messages as wire
from cst_ros.ros.network import (
    LEASE_SECONDS,
    NETWORKS,
    PROFILE_ENV,
    default_network,
    network_env,
)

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
DRIVE_TOPIC = wire.resolve(wire.DRIVE.name, CONTROLLER[2], CONTROLLER[3])
# with recording, these wait for the recorder: their ~/publish_transitions or ~/run starts them
# (fvi_transfer needs pi_tr, which comes only after the gate)
_GATED = {
    proc: wire.resolve(
        (wire.PUBLISH_TRANSITIONS if module == "simulator_node" else wire.RUN).name, ns, name
    )
    for proc, module, ns, name, params in GRAPH
    if module == "simulator_node" or params.get("mode") in ("source", "no_transfer", "uniform")
}
# mode -> the FVI node's result topic
RESULTS = {
    params["mode"]: wire.resolve(wire.RESULT.name, ns, name)
    for _, module, ns, name, params in GRAPH
    if module == "fvi_node"
}
# the graph's target arms: cst_ros.core.experiment.ARMS without "guarded" (in the graph the
# guard runs inside fvi_transfer with guard.enabled); no scipy import here
ARMS = ("transfer", "no_transfer", "uniform")
DIAGNOSTICS = {
    "chi": wire.launched_names(wire.CHI_DIAGNOSTICS, GRAPH)[0],
    "pi_tr": wire.launched_names(wire.PI_TR_DIAGNOSTICS, GRAPH)[0],
}
RECORDER = "bag_recorder"  # the recorder's process name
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


def parse_args(argv: list[str]) -> argparse.Namespace:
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
        help="after the target arms end, drive the target's live system this long from a "
        "reset with the best policy (controller_node; prints a 'closed loop:' line)",
    )
    p.add_argument(
        "--plot",
        action="store_true",
        help="after the run, draw the bag's pictures next to it (`cst-ros bag plot`)",
    )
    p.add_argument("--quiet", action="store_true", help="do not echo the nodes' log lines")
    hosts = p.add_argument_group(
        "several hosts",
        "one `cst-ros launch` per host, all with the same experiment, --domain-id and "
        "--network subnet: the lead (without --join) runs its --nodes, the recorder and the "
        "monitor; each other host runs `--join --nodes ...`. See README, 'Several hosts'.",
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
    if a.plot and a.no_record:
        p.error("--plot draws the bag: it needs recording (drop --no-record)")
    if a.drive and a.distributed:
        p.error("--drive runs on one host only (the controller would need the lead's graph)")
    a.graph = [*GRAPH, CONTROLLER] if a.drive else list(GRAPH)
    if a.drive:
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


class LaunchError(RuntimeError):
    """Ends the launch with one line on stderr and exit code 1."""


class _MonitorError(RuntimeError):
    """A monitor callback could not handle a message (names the topic)."""


class _GraphWatch:
    """Which of some nodes have left the ROS graph, looked up at most once per ``every`` s
    (called from a wait's predicate, which runs every 0.1 s)."""

    def __init__(self, node, every=1.0):
        self.node, self.every, self.checked = node, every, 0.0

    def gone(self, names):
        now = time.monotonic()
        if not names or now < self.checked + self.every:
            return []
        self.checked = now
        present = {
            f"{ns.rstrip('/')}/{name}" for name, ns in self.node.get_node_names_and_namespaces()
        }
        return [n for n in names if n not in present]


def _report_final_and_close(background, reporter, prompt):
    """Publish a launch node's final counts (the short wait after a death), then close it."""
    from cst_ros.ros import sent

    try:
        if reporter is not None and background.context.ok():
            reporter.final(sent.PROMPT_ACK_TIMEOUT if prompt else sent.FINAL_ACK_TIMEOUT)
    finally:
        background.close()


def _guard(topic, callback):
    """``callback`` whose failure names the topic (BackgroundNode logs and reports it)."""

    def run(msg):
        try:
            callback(msg)
        except Exception as exc:
            raise _MonitorError(
                f"{topic}: cannot handle a message: {type(exc).__name__}: {exc}"
            ) from exc

    return run


class _Monitor:
    """Collects the latched results and diagnostics of the run in this process and
    publishes the run's parameters, latched, on /cst_ros/experiment (for bag evaluate).

    A message a callback cannot handle is logged (one line) and becomes a problem that
    ends the launch at once, instead of a result that never arrives; ``notify`` (the
    supervisor's) is called on every change so that the launch's wait wakes up."""

    def __init__(self, experiment_json, run_id, notify=None):
        from cst_ros.ros.background import BackgroundNode
        from cst_ros.ros.sent import SentReporter

        self.run_id = run_id
        self.notify = notify
        self.background = BackgroundNode("_cst_launch_monitor", on_error=self._on_error)
        self.node = self.background.node
        self.results, self.diagnostics = {}, {}
        self.drive = None  # the controller's ~/drive result (--drive)
        self.problems = []  # error results, results of other runs: the first one ends the run
        # set once the first gated node was told to start: from then on the run is under way
        # (a node may already be working while the other gates are still being opened)
        self.run_begun = False
        self.changed = threading.Event()
        self.reporter = SentReporter(self.node, run_id=run_id)
        self.matched = {}  # node name -> topic -> subscriptions its publishers matched
        self.final = set()  # node names whose final counts of this run arrived
        self._graph = _GraphWatch(self.node)
        self.joined = {}  # launches that joined from other hosts: name -> last status
        self.status_pub = self.node.publish_on(wire.LAUNCH_STATUS)
        # a message the monitor cannot handle ends the launch (_guarded), not a log line
        inputs = [
            (wire.LAUNCH_STATUS, self._on_status, wire.LAUNCH_STATUS.name),
            (wire.SENT, self._on_sent, wire.SENT.name),
            (wire.DRIVE, self._on_drive, DRIVE_TOPIC),
        ]
        inputs += [
            (wire.RESULT, lambda m, k=key, t=topic: self._on_result(k, t, m), topic)
            for key, topic in RESULTS.items()
        ]
        inputs += [
            (wire.CHI_DIAGNOSTICS, lambda m, k=key, t=topic: self._on_diag(k, t, m), topic)
            for key, topic in DIAGNOSTICS.items()
        ]
        for entry, callback, topic in inputs:
            self.node.subscribe(entry, self._guarded(topic, callback), topic, guarded=False)
        self.experiment_json = experiment_json
        self.experiment_pub = self.node.publish_on(wire.EXPERIMENT)
        self.experiment_pub.publish(wire.EXPERIMENT.msg_type(data=experiment_json))

    def _guarded(self, topic, callback):
        return _guard(topic, callback)

    def _on_error(self, exc):
        # after BackgroundNode's log line: end the launch with it (one line)
        self.problems.append(f"the launch monitor failed: {exc}")
        self._changed()

    def _changed(self):
        self.changed.set()
        if self.notify is not None:
            self.notify()

    def publish_gate(self, started_ns):
        """Publish /cst_ros/experiment again with the start gate's time: what a publisher
        sent before it (a joint_states stream) cannot be expected in the bag in full."""
        data = wire.decode_experiment(self.experiment_json)
        data["started_ns"] = started_ns
        self.experiment_pub.publish(wire.encode_json(data))

    def wait_recorded(self, timeout, recorder="bag_recorder", abort=None):
        """Wait until the recorder subscribes to every published topic; the ones it misses."""
        deadline = time.monotonic() + timeout
        while True:
            missing = [
                t
                for t, _ in self.node.get_topic_names_and_types()
                if self.node.count_publishers(t)
                and recorder
                not in {i.node_name for i in self.node.get_subscriptions_info_by_topic(t)}
            ]
            if not missing or time.monotonic() > deadline:
                return missing
            reason = abort() if abort else None
            if reason:
                raise LaunchError(reason)
            time.sleep(0.05)  # rclpy offers no graph-change wait; the recorder polls at 0.1 s

    def _on_sent(self, msg):
        self._changed()
        for status in msg.status:
            self.matched[status.name] = {
                kv.key[len("matched ") :]: int(kv.value)
                for kv in status.values
                if kv.key.startswith("matched ")
            }
            ours = any(kv.key == "run_id" and kv.value == self.run_id for kv in status.values)
            if status.message == "final" and ours:
                self.final.add(status.name)

    def _on_status(self, msg):
        status = wire.decode_launch_status(msg)
        if status["run_id"] != self.run_id or status["role"] != "join":
            return
        self.joined[status["launch"]] = status
        if status["state"] == "failed":
            self.problems.append(
                f"{status['launch']} (running {', '.join(status['nodes']) or 'nothing'}) "
                f"failed: {status['reason']}"
            )
        self._changed()

    def publish_status(self, state, reason="", nodes=()):
        """This launch's part of the run on /cst_ros/launch_status (several hosts)."""
        self.status_pub.publish(
            wire.encode_launch_status(
                self.run_id, self.node.get_fully_qualified_name(), "lead", state, reason, nodes
            )
        )

    def watch_graph(self, names):
        """A problem if one of ``names`` (nodes on other hosts) has left the ROS graph,
        which DDS tells when they end or when their participant's lease expires (a frozen
        process, a host gone: 6 s, ``network.LEASE_SECONDS``); looked at once a second;
        False while all are there."""
        gone = self._graph.gone(names)
        if gone:
            self.problems.append(
                f"{', '.join(gone)} left the ROS graph (no DDS announcement for "
                f"{LEASE_SECONDS} s: frozen, their host unreachable, or ended without a word)"
            )
        return bool(gone)

    def wait_final(self, names, timeout):
        """Wait until the final counts of ``names`` arrived; the ones still missing."""
        deadline = time.monotonic() + timeout
        while True:
            missing = sorted(set(names) - self.final)
            if not missing or time.monotonic() > deadline:
                return missing
            self.changed.wait(0.05)
            self.changed.clear()

    def wait_matched(self, nodes, timeout, abort=None):
        """Wait until every publisher of ``nodes`` has matched every subscription of its
        topic in the graph (the nodes report it on /cst_ros/sent): a volatile writer sends
        nothing to a reader it has not matched, even if that reader matched the writer.
        Returns what is still unmatched after ``timeout``."""
        deadline = time.monotonic() + timeout
        while True:
            pending = []
            for name in nodes:
                topics = self.matched.get(name)
                if topics is None:
                    pending.append(f"{name}: no report yet")
                    continue
                for topic, n in topics.items():
                    need = self.node.count_subscribers(topic)
                    if n < need:
                        pending.append(f"{topic} ({name}: {n} of {need})")
            if not pending or time.monotonic() > deadline:
                return pending
            reason = abort() if abort else None
            if reason:
                raise LaunchError(reason)
            self.changed.wait(0.05)  # woken by every report; graph changes are polled
            self.changed.clear()

    def start_run(self, timeout=30.0, abort=None):
        """Call the gated nodes' start services (std_srvs/Trigger); ``abort()`` (a reason
        or None) is checked while waiting, so a process that dies ends the wait at once."""
        Trigger = wire.RUN.msg_type  # noqa: N806 - the service class

        def check():
            reason = abort() if abort else None
            if reason:
                raise LaunchError(reason)

        for name in _GATED.values():
            client = self.node.create_client(Trigger, name)
            deadline = time.monotonic() + timeout
            while not client.wait_for_service(timeout_sec=0.25):
                check()
                if time.monotonic() > deadline:
                    raise LaunchError(f"service {name} did not appear within {timeout:g} s")
            done = threading.Event()
            self.run_begun = True
            future = client.call_async(Trigger.Request())
            future.add_done_callback(lambda _f, ev=done: ev.set())
            while not done.wait(0.25):
                check()
                if time.monotonic() > deadline:
                    break
            if not done.is_set() or not future.result().success:
                raise LaunchError(
                    f"{name} did not start: "
                    f"{future.result().message if future.done() else 'no reply'}"
                )

    def _on_result(self, key, topic, msg):
        try:
            result = wire.decode_json_object(msg, "result")
        except ValueError as exc:
            self.problems.append(f"{topic}: unreadable result ({exc})")
        else:
            if result.get("run_id") != self.run_id:
                self.problems.append(
                    f"{topic}: a result of run {result.get('run_id')!r}, not of this run "
                    f"{self.run_id!r}: another launch shares ROS_DOMAIN_ID "
                    f"{os.environ.get('ROS_DOMAIN_ID')}"
                )
            elif "error" in result:
                self.problems.append(f"{topic}: the run failed: {result['error']}")
            else:
                self.results[key] = result
        self._changed()

    def _on_drive(self, msg):
        result = wire.decode_json_object(msg, "drive")
        if result.get("run_id") != self.run_id:
            self.problems.append(
                f"{DRIVE_TOPIC}: a drive of run {result.get('run_id')!r}, not of this run"
            )
        elif "error" in result:
            self.problems.append(f"{DRIVE_TOPIC}: the drive failed: {result['error']}")
        else:
            self.drive = result
        self._changed()

    def _on_diag(self, key, topic, msg):
        values = wire.decode_diagnostics(msg)
        if values is not None:
            if values.get("run_id", self.run_id) != self.run_id:
                self.problems.append(
                    f"{topic}: diagnostics of run {values.get('run_id')!r}, "
                    f"not of this run {self.run_id!r}: another launch shares "
                    f"ROS_DOMAIN_ID {os.environ.get('ROS_DOMAIN_ID')}"
                )
            else:
                self.diagnostics[key] = values
        self._changed()

    def close(self, prompt=False):
        _report_final_and_close(self.background, self.reporter, prompt)

    def context_ok(self):
        return self.background.context.ok()


class _Joiner:
    """The node of a launch that joined a lead's run from another host (``--join``): it
    learns the run from the lead's /cst_ros/experiment, tells its part and its end on
    /cst_ros/launch_status and sees the lead's end there; it reports its own counts on
    /cst_ros/sent like every process of the run."""

    def __init__(self, notify):
        import re
        import socket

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
        self._graph = _GraphWatch(self.node)
        self.status_pub = self.node.publish_on(wire.LAUNCH_STATUS)
        for topic, callback in (
            (wire.EXPERIMENT, self._on_experiment),
            (wire.LAUNCH_STATUS, self._on_status),
        ):
            self.node.subscribe(topic, _guard(topic.name, callback), guarded=False)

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
    def lead(self):
        """The lead's latest status of the adopted run (None before one came)."""
        return self.leads.get(self.run_id)

    def adopt(self, run_id):
        """Take part in run ``run_id``: from now on this process reports its counts."""
        from cst_ros.ros.sent import SentReporter

        self.run_id = run_id
        self.reporter = SentReporter(self.node, run_id=run_id)

    def watch_lead(self):
        """A problem if the lead's node has left the ROS graph (its host went away: DDS
        tells when the lease expires); looked at once a second."""
        if self.lead is None or not self._graph.gone([self.lead["launch"]]):
            return False
        self.problems.append(
            f"the lead {self.lead['launch']} left the ROS graph (its host is unreachable, "
            f"or it ended without a word)"
        )
        return True

    def lead_ended(self):
        return self.lead is not None and self.lead["state"] != "running"

    def publish_status(self, state, reason="", nodes=()):
        self.status_pub.publish(
            wire.encode_launch_status(
                self.run_id or "", self.node.get_fully_qualified_name(), "join", state, reason,
                nodes,
            )
        )  # fmt: skip

    def close(self, prompt=False):
        _report_final_and_close(self.background, self.reporter, prompt)


def _differences(params_file, lead_parameters):
    """The parameters in which this host's experiment file differs from the lead's run."""
    from cst_ros.core.config import ExperimentConfig

    overrides = {k: lead_parameters.get(k) for k in ("samples", "seed")}
    try:
        here = ExperimentConfig.from_yaml(params_file).with_values(overrides).to_parameters()
    except ValueError as exc:
        return [f"this host's file is refused: {exc}"]
    here = json.loads(json.dumps(here))
    keys = sorted(set(here) | set(lead_parameters))
    return [
        f"{k}: here {here.get(k)!r}, the lead {lead_parameters.get(k)!r}"
        for k in keys
        if here.get(k) != lead_parameters.get(k)
    ]


def _join(args, sup, stop):
    """``--join``: run this host's nodes in the lead's run; the exit code."""
    from cst_ros.ros.supervisor import ProcessEnded

    joiner = _Joiner(sup.notify)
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
        differ = _differences(args.params_file, params)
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
        _start_nodes(sup, args, params["samples"], params["seed"], run_id, gated=True)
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
        reason = _one_line(exc)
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


def arm_rows(results: dict, diagnostics: dict) -> list[dict]:
    """The target arms' results as core-library rows, with the near-optimal fields
    (``experiment.add_near_optimal``); the transfer arm's ``pi_tr_seconds`` are the
    mapper's and transfer node's fit seconds, as in ``cst-ros table1``."""
    from cst_ros.core.experiment import add_near_optimal

    pi_tr_seconds = sum(
        float(diagnostics.get(k, {}).get("fit_seconds", 0.0)) for k in ("chi", "pi_tr")
    )
    rows = [
        {
            **results[arm],
            "arm": arm,
            "experiment": "graph",
            "seed": 0,
            "samples": 0,
            "pi_tr_seconds": pi_tr_seconds,
        }
        for arm in ARMS
        if arm in results
    ]
    return add_near_optimal(rows) if len(rows) == len(ARMS) else rows


def format_results(results: dict, diagnostics: dict, experiment: str, n: int, seed: int) -> str:
    from cst_ros.core.experiment import speedups

    src = results.get("source", {})
    lines = [
        f"\n{experiment}: seed {seed}, n = {n} target samples",
        f"pi1* (source FVI): {src.get('source_score_metric', 'final_reward').replace('_', ' ')} "
        f"{src.get('source_score', src.get('source_final_reward', float('nan'))):.3f}, "
        f"{src.get('source_iterations', '-')} outer iterations, "
        f"{src.get('source_seconds', float('nan')):.2f} s",
        f"chi: matched fraction {diagnostics.get('chi', {}).get('matched_fraction', '-')}; "
        f"pi_tr: accepted fraction {diagnostics.get('pi_tr', {}).get('accepted_fraction', '-')}",
        f"{'arm':<12} | {'reward A1':>10} | {'reward A4':>10} | {'per-step A1':>11} | "
        f"{'A4 rounds':>9} | {'stop':<11} | {'A4 s':>7} | {'rounds→near':>11} | {'s→near':>7}",
    ]
    rows = arm_rows(results, diagnostics)
    if any(r.get("model") == "learned" for r in rows):
        lines.insert(3, "target FVI planned on a model learned from /target/transitions")
    guard = results.get("transfer", {})
    if "guard_accepted" in guard:
        verdict = "accepted" if guard["guard_accepted"] else "refused (random prior)"
        lines.insert(3, f"negative-transfer guard: {verdict}, score {guard['guard_score']:+.4f}")

    def num(r, key, fmt):
        v = r.get(key)
        return "-" if v is None else fmt.format(v)

    metric = next((r["score_metric"] for r in rows if "score_metric" in r), "final_reward")
    if metric != "final_reward":
        lines.insert(3, f"reward = the target's {metric.replace('_', ' ')}")
    for r in rows:
        lines.append(
            f"{r['arm']:<12} | {r.get('fixed_' + metric, float('nan')):>10.3f} | "
            f"{r.get('alg4_' + metric, float('nan')):>10.3f} | "
            f"{r.get('fixed_mean_reward', float('nan')):>11.3f} | "
            f"{r.get('alg4_iterations', '-'):>9} | {r.get('alg4_stop_reason', '-'):<11} | "
            f"{num(r, 'alg4_total_seconds', '{:.2f}'):>7} | "
            f"{num(r, 'alg4_rounds_to_near_optimal', '{}'):>11} | "
            f"{num(r, 'alg4_seconds_to_near_optimal', '{:.2f}'):>7}"
        )
    if len(rows) == len(ARMS):
        lines.append(
            f"near-optimal: monitor reward >= 0.95 x {rows[0]['near_optimal_reference']:.3f}"
            f" (the best any arm reached); transfer seconds include chi and pi_tr"
        )
        for sp in speedups(rows):
            value = "not reached by both" if sp["geomean"] is None else f"{sp['geomean']:.2f}x"
            lines.append(
                f"speed-up vs {sp['baseline']:<11} in {sp['metric']:<7}: {value} "
                f"(one seed; `cst-ros speedup` gives the CI over seeds)"
            )
    return "\n".join(lines)


def _start_nodes(sup, args, n, seed, run_id, gated):
    """Start this host's processes of GRAPH (``args.nodes``); ``gated``: the simulators and
    the FVI nodes of ``_GATED`` wait for their start service (``autostart:=false``)."""
    for proc, module, ns, node, extra in args.graph:
        if proc not in args.nodes:
            continue
        if module == "controller_node":
            extra = {**extra, "drive_seconds": float(args.drive)}
        if gated and proc in _GATED:
            extra = {**extra, "autostart": False}
        if module == "fvi_node" and extra["mode"] != "source":
            extra = {**extra, "model": args.model}
        params = {**extra, "samples": n, "seed": seed, "run_id": run_id}
        sup.start(proc, node_command(module, ns, node, args.params_file, params))


def _start_graph(args, sup, record, bag, n, seed, run_id, holder):
    """Start the recorder (if ``record``), the monitor and every node; the monitor goes
    into ``holder`` as soon as it exists, so that the caller closes it whatever fails
    after."""
    from cst_ros.bag_evaluate import experiment_message_data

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
    reporters = ["/_cst_launch_monitor"] + [
        f"{ns.rstrip('/')}/{node}" for _, _, ns, node, _ in args.graph
    ]
    monitor = _Monitor(
        experiment_message_data(
            args.params_file, {"samples": n, "seed": seed}, run_id=run_id, reporters=reporters
        ),
        run_id,
        notify=sup.notify,
    )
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
    _start_nodes(sup, args, n, seed, run_id, gated)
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
        missing = monitor.wait_recorded(timeout=30, abort=abort)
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
    started_ns = time.time_ns()
    monitor.start_run(abort=abort)
    monitor.publish_gate(started_ns)
    return monitor


def _wait_for_results(sup, monitor, stop, timeout, remote=()):
    """Wait for the three arms' results; (exit code 0, 1 or 130, the error line or '').
    ``remote``: the nodes on other hosts, watched in the graph."""
    return _wait_for(
        sup,
        monitor,
        stop,
        timeout,
        lambda: monitor.watch_graph(remote) or all(k in monitor.results for k in ARMS),
        "the run",
        lambda: f"timed out after {timeout:g} s; have results {sorted(monitor.results)}",
    )


def _wait_for_drive(sup, monitor, stop, timeout):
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


def _wait_for(sup, monitor, stop, timeout, done, during, timed_out):
    """Until ``done()``, a stop, a problem of the monitor or a process's end; (exit code
    0, 1 or 130, the error line or '')."""
    from cst_ros.ros.supervisor import ProcessEnded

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


def closed_loop_line(drive: dict) -> str:
    """The launch's one line on the drive: the final policy's leg, then pi_tr's."""

    def leg(d):
        late = d.get("applied_late", 0) + d.get("not_commanded", 0)
        return (
            f"{d['steps']} steps ({d['seconds']:g} s) with {d['policy']} from "
            f"{[round(x, 3) for x in d['start']]}: return {d['return']:.4g}, final-state "
            f"reward {d['final_reward']:.4g}"
            + (f", {late} step(s) not under the policy's command" if late else "")
        )

    others = [d for d in drive.get("legs", [])[:-1]]
    return (
        f"closed loop: {leg(drive)}; latency p50 {drive['latency_p50_ms']:.2f} ms, p99 "
        f"{drive['latency_p99_ms']:.2f} ms, {drive['misses']} missed period(s)"
        + "".join(f"; before it {leg(d)}" for d in others)
    )


MAX_DOMAIN_ID = 232  # Fast DDS's ports (7400 + 250 d + ...) must stay below 65536


def _domain_problem(value, source: str) -> str | None:
    if isinstance(value, str):
        try:
            value = int(value.strip(), 10)
        except ValueError:
            return (
                f"{source}={value!r}: expected an integer in [0, {MAX_DOMAIN_ID}] "
                f"(unset ROS_DOMAIN_ID for a free one)"
            )
    if not 0 <= value <= MAX_DOMAIN_ID:
        return (
            f"{source}={value}: expected an integer in [0, {MAX_DOMAIN_ID}] (the DDS ports "
            f"of a larger one do not exist; a negative one would be domain 0, shared)"
        )
    return None


def _memory_problem(config) -> str | None:
    """A sample count whose Algorithm 4 cannot fit in this machine's available memory:
    a lower bound, the three target FVI nodes' sample sets with their successors and
    features (float64) in the rounds that must run (two when samples accumulate)."""
    from cst_ros.core.features import Features
    from cst_ros.core.tasks import make_system

    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            info = dict(line.split(":", 1) for line in f)
        available = int(info["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return None  # not Linux: not checked
    target = make_system(**config.target.system)
    p = Features.for_system(config.target.features, target).n_features
    A, d, n = target.n_actions, target.state_dim, config.samples
    rounds = 2 if config.fvi.sample_handling == "accumulate" else 1
    need = 3 * 8 * rounds * n * (A + 1) * (p + d)
    if need <= available:
        return None
    return (
        f"samples={n}: the three target FVI nodes need at least {need / 2**30:.1f} GiB "
        f"({rounds} round(s) of n x (|A2| + 1) = {A + 1} states and their {p} features, "
        f"float64, each), more than the {available / 2**30:.1f} GiB available here"
    )


# The bag's size, estimated from the default run (mass_spring, n = 1000: 7.6 MB) with a
# margin: a fixed part (descriptions, the source task, the models) and one per sample
BAG_BASE_BYTES, BAG_BYTES_PER_SAMPLE = 5_000_000, 8_000


def _disk_problem(samples: int) -> str | None:
    """A disk too small for the run's bag under runs/, or None."""
    from cst_ros.bag.writer import disk_of, disk_text

    need = BAG_BASE_BYTES + BAG_BYTES_PER_SAMPLE * samples
    _, free, _ = disk_of("runs")
    if free >= need:
        return None
    return (
        f"runs/: the bag needs about {need / 1e6:.0f} MB (estimate: 5 MB + 8 kB per sample, "
        f"n = {samples}), {disk_text('runs')}; free space, run elsewhere or --no-record"
    )


def check_inputs(args: argparse.Namespace) -> str | None:
    """What `cst-ros launch` refuses before it starts a process: the experiment file (YAML,
    its structure, unknown keys, every value, the kinds), --samples/--seed, the domain
    ($ROS_DOMAIN_ID; argparse checks --domain-id), a sample count too large for this
    machine's memory and a bag too large for its disk.  The reason as one line, or None."""
    from cst_ros.core.config import ExperimentConfig, did_you_mean, flatten, load_parameters

    env_domain = os.environ.get("ROS_DOMAIN_ID")
    if env_domain:
        problem = _domain_problem(env_domain, "ROS_DOMAIN_ID")
        if problem:
            return problem
    own: set[str] = set()
    try:
        flat = flatten(load_parameters(args.params_file))
        try:
            config = ExperimentConfig.from_parameters(flat)
        except ValueError as exc:
            if "unknown parameter" not in str(exc):
                raise
            # a node's own option in the file (imports the nodes, rclpy: only then)
            from cst_ros.nodes.common import node_option_names

            own = node_option_names()
            config = ExperimentConfig.from_parameters(
                {k: v for k, v in flat.items() if k not in own}
            )
        overrides = {"samples": args.samples} if args.samples else {}
        if args.seed is not None:
            overrides["seed"] = args.seed
        config = config.with_values(overrides)
        if not args.no_record:
            problem = _disk_problem(config.samples)
            if problem:
                return problem
    except ValueError as exc:
        text = str(exc)
        if "unknown parameter" in text and "did you mean" not in text:
            unknown = re.findall(r"'([\w.]+)'", text.split(";")[0])
            known = list(ExperimentConfig().to_parameters()) + sorted(own)
            text += did_you_mean(unknown, known)
        return f"{args.params_file}: {text}" if args.params_file not in text else text
    return _memory_problem(config)


def _check_domain(args, env_domain):
    """Refuse a domain that already has participants on this host (unless --share-domain)."""
    from cst_ros.ros.supervisor import domain_in_use

    chosen = args.domain_id if args.domain_id is not None else env_domain
    if chosen is None or args.share_domain or not domain_in_use(chosen):
        return None
    source = "--domain-id" if args.domain_id is not None else "$ROS_DOMAIN_ID"
    return (
        f"ROS_DOMAIN_ID {chosen} ({source}) already has participants on this host "
        f"(another launch or ROS tool?); choose another --domain-id, unset ROS_DOMAIN_ID "
        f"for a free one, or pass --share-domain"
    )


def _check_bag(bag, run_id, allow_loss):
    """Print what the bag proves; returns False if it is not proven complete."""
    from cst_ros.bag.counts import check, summary_line
    from cst_ros.bag.reader import BagError, recover

    try:
        result = check(bag, run_id=run_id)
    except BagError as exc:
        print(f"cst-ros launch: bag: {exc}", file=sys.stderr)
        return False
    if result["truncated"]:
        fixed = bag[: -len(".mcap")] + ".recovered.mcap"
        try:
            report = recover(bag, fixed, overwrite=True)
            print(
                f"cst-ros launch: bag {bag} was cut; recovered {report['messages']} messages "
                f"into {fixed}",
                file=sys.stderr,
            )
        except BagError as exc:
            print(
                f"cst-ros launch: bag {bag} was cut and cannot be recovered: {exc}",
                file=sys.stderr,
            )
        except OSError as exc:  # a full disk: the cut bag stays, for `bag recover` elsewhere
            from cst_ros.bag.writer import disk_text

            print(
                f"cst-ros launch: bag {bag} was cut and cannot be recovered next to it: "
                f"{exc.strerror} ({disk_text(bag)}); `cst-ros bag recover` it elsewhere",
                file=sys.stderr,
            )
    line = (
        f"bag check: {summary_line(result)}  (details: cst-ros bag check {os.path.relpath(bag)})"
    )
    print(line, file=sys.stdout if not result["problems"] else sys.stderr, flush=True)
    return not result["problems"] or allow_loss


def main(argv: list[str] | None = None) -> int:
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
    import uuid

    from cst_ros.core.config import ExperimentConfig, load_parameters
    from cst_ros.ros.early_signals import stop_on_signals
    from cst_ros.ros.supervisor import Supervisor

    # Checked here, before any process starts (each node checks them again as it declares
    # them): a bad file, key, value, domain or size is one line in well under a second,
    # not a refusal after every process has started
    problem = check_inputs(args)
    if problem:
        print(f"cst-ros launch: error: {problem}", file=sys.stderr)
        return 1
    file_params = load_parameters(args.params_file)
    n = args.samples or file_params.get("samples", ExperimentConfig.samples)
    seed = file_params.get("seed", ExperimentConfig.seed) if args.seed is None else args.seed
    env_domain = os.environ.get("ROS_DOMAIN_ID")
    if args.distributed and args.domain_id is None and not env_domain:
        print(
            "cst-ros launch: error: a run on several hosts needs one domain: give the same "
            "--domain-id (or ROS_DOMAIN_ID) on every host",
            file=sys.stderr,
        )
        return 1
    # a joiner shares the lead's domain by design
    problem = None if args.join else _check_domain(args, int(env_domain) if env_domain else None)
    if problem:
        print(f"cst-ros launch: error: {problem}", file=sys.stderr)
        return 1
    out = open(os.devnull, "w") if args.quiet else sys.stdout
    sup = Supervisor(
        domain_id=args.domain_id,
        output=out,
        env=network_env(args.network),
        discovery_range=None,  # network_env's
    )
    record = not args.no_record
    name = args.name or time.strftime(
        f"{os.path.splitext(os.path.basename(args.experiment))[0]}_%Y_%m_%d-%H_%M_%S"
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
            return _join(args, sup, stop)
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
        print(f"cst-ros launch: error: {bag} exists; choose another --name", file=sys.stderr)
        return 1
    started = threading.Event()

    def on_signal(_signum):
        if not started.is_set():
            raise KeyboardInterrupt  # interrupts the start-up wherever it waits
        sup.notify()

    # the one shutdown path (cst_ros.ros.early_signals); the old handlers come back after
    with stop_on_signals(on_signal) as stop:
        try:
            try:
                monitor = _start_graph(args, sup, record, bag, n, seed, run_id, holder)
            except KeyboardInterrupt:
                raise
            except Exception as exc:  # noqa: BLE001 - a node died, a start failed: one line
                reason = _one_line(exc)
                print(f"cst-ros launch: error: {reason}", file=sys.stderr)
                return 1
            started.set()
            code, reason = _wait_for_results(sup, monitor, stop, args.timeout, _remote(args))
            if code == 0 and args.drive:
                code, reason = _wait_for_drive(sup, monitor, stop, args.drive + 60.0)
            if code == 130:
                print("cst-ros launch: interrupted, stopping the nodes", file=sys.stderr)
            elif code:
                print(f"cst-ros launch: error: {reason}", file=sys.stderr)
        except KeyboardInterrupt:
            print(
                "cst-ros launch: interrupted while starting, stopping the nodes", file=sys.stderr
            )
            code, reason = 130, "interrupted while starting"
        finally:
            started.set()  # a second Ctrl-C while stopping must not raise in the middle of it
            _stop_lead(args, sup, holder, code, reason)
    monitor = holder[0] if holder else None
    complete = monitor is not None and code == 0
    # the results first (the JSON is small): a bag that then fails its check, or a full
    # disk, does not take complete results with it
    if complete and args.json and not _write_json(args, monitor, n, seed, run_id):
        code = 1
    if complete:
        print(format_results(monitor.results, monitor.diagnostics, args.experiment, n, seed))
        if monitor.drive is not None:
            print(closed_loop_line(monitor.drive))
        print(
            f"\npipeline wall time: {time.perf_counter() - t0:.1f} s "
            f"({len(args.graph)} node processes, all stopped)"
        )
    if record and os.path.exists(bag):
        if not _check_bag(bag, run_id, args.allow_loss) and code == 0:
            print(
                "cst-ros launch: error: the bag is not proven complete (--allow-loss to "
                "accept that)",
                file=sys.stderr,
            )
            code = 1
        elif complete:
            print(f"bag: {bag}  (cst-ros bag info / evaluate {os.path.relpath(bag)})")
            if args.plot:
                _plot(bag)
    return code


def _plot(bag):
    """The bag's pictures next to it, one line each; a failure is a line, not the run's."""
    try:
        from cst_ros.bag_plot import plot_bag

        files = plot_bag(bag, os.path.dirname(bag))
    except (SystemExit, Exception) as exc:  # noqa: BLE001 - the run is done and recorded
        print(f"cst-ros launch: could not draw {bag}: {_one_line(exc)}", file=sys.stderr)
        return
    drawn = [os.path.relpath(f) for f in files.values() if f]
    print(f"pictures: {', '.join(drawn)}")


def _write_json(args, monitor, n, seed, run_id) -> bool:
    """Write the run's results to ``--json``; False (and one line) if it cannot be."""
    doc = {
        "experiment": args.experiment,
        "samples": n,
        "seed": seed,
        "run_id": run_id,
        "results": monitor.results,
        "arms": arm_rows(monitor.results, monitor.diagnostics),
        "diagnostics": monitor.diagnostics,
    }
    if monitor.drive is not None:
        doc["closed_loop"] = monitor.drive
    path = os.path.abspath(args.json)
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        text = json.dumps(doc, indent=1)
        with open(path + ".partial", "w") as f:
            f.write(text)
        os.replace(path + ".partial", path)
        return True
    except OSError as exc:
        from contextlib import suppress

        from cst_ros.bag.writer import disk_text

        with suppress(OSError):
            os.unlink(path + ".partial")
        print(
            f"cst-ros launch: error: could not write {args.json}: {exc.strerror} "
            f"({disk_text(path)})",
            file=sys.stderr,
        )
        return False


def _remote(args):
    """The graph's nodes that run on other hosts (``--nodes``)."""
    return [f"{ns.rstrip('/')}/{n}" for proc, _, ns, n, _ in GRAPH if proc not in args.nodes]


def _stop_lead(args, sup, holder, code, reason):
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
        remote = _remote(args) + [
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


def _one_line(exc):
    text = " ".join(str(exc).split())
    if isinstance(exc, (LaunchError, RuntimeError, TimeoutError)) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
