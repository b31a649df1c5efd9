"""The launch's own ROS node: it watches the run from inside the `cst-ros launch` process.

:class:`Monitor` (the lead's) collects the latched results and diagnostics, publishes
the run's parameters on /cst_ros/experiment, opens the start gate and sees other hosts'
launches on /cst_ros/launch_status; what it shares with the joiner's node is in
:mod:`cst_ros.launch.watch`.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterable
from functools import partial

from cst_ros.launch.errors import LaunchError
from cst_ros.launch.graph import (
    DIAGNOSTICS,
    DRIVE_TOPIC,
    GATED,
    GRAPH,
    PROGRESS,
    RECORDER,
    RESULTS,
)
from cst_ros.launch.watch import GraphWatch, report_final_and_close, subscribe
from cst_ros.ros import messages as wire
from cst_ros.ros.network import LEASE_SECONDS

# the start services of the gated nodes, in GRAPH order
GATE_SERVICES = [
    wire.resolve(
        (wire.PUBLISH_TRANSITIONS if module == "simulator_node" else wire.RUN).name, ns, name
    )
    for proc, module, ns, name, _ in GRAPH
    if proc in GATED
]


class Monitor:
    """Collects the latched results and diagnostics of the run in this process and
    publishes the run's parameters, latched, on /cst_ros/experiment (for bag evaluate).

    A message a callback cannot handle is logged (one line) and becomes a problem that
    ends the launch at once, instead of a result that never arrives; ``notify`` (the
    supervisor's) is called on every change so that the launch's wait wakes up."""

    def __init__(
        self,
        experiment_json: str,
        run_id: str,
        notify: Callable | None = None,
        say: Callable[[str], None] | None = None,
    ):
        from cst_ros.ros.background import BackgroundNode
        from cst_ros.ros.sent import SentReporter

        self.run_id = run_id
        self.notify = notify
        self.say = say or (lambda _text: None)  # the launch's progress lines
        self.background = BackgroundNode("_cst_launch_monitor", on_error=self._on_error)
        self.node = self.background.node
        self.results, self.diagnostics = {}, {}
        self.drive = None  # the controller's ~/drive result (--drive)
        self.problems = []  # error results, results of other runs: the first one ends the run
        # results and diagnostics of other runs: another run in the domain can mix its
        # transitions and model replies into this one's, which no run id shows, so one seen
        # at any time before the report refuses the run (main), not only one that came
        # before this run's last result
        self.foreign = []
        # set once the first gated node was told to start: from then on the run is under way
        # (a node may already be working while the other gates are still being opened)
        self.run_begun = False
        self.changed = threading.Event()
        self.reporter = SentReporter(self.node, run_id=run_id)
        self.matched = {}  # node name -> topic -> subscriptions its publishers matched
        self.final = set()  # node names whose final counts of this run arrived
        self._graph = GraphWatch(self.node)
        self.joined = {}  # launches that joined from other hosts: name -> last status
        self.status_pub = self.node.publish_on(wire.LAUNCH_STATUS)
        subscribe(self.node, wire.LAUNCH_STATUS, self._on_status)
        subscribe(self.node, wire.SENT, self._on_sent)
        for key, topic in RESULTS.items():
            subscribe(self.node, wire.RESULT, partial(self._on_result, key, topic), name=topic)
        for mode, topic in PROGRESS.items():
            subscribe(self.node, wire.PROGRESS, partial(self._on_progress, mode), name=topic)
        subscribe(self.node, wire.DRIVE, self._on_drive, name=DRIVE_TOPIC)
        for key, topic in DIAGNOSTICS.items():
            on_diag = partial(self._on_diag, key, topic)
            subscribe(self.node, wire.CHI_DIAGNOSTICS, on_diag, name=topic)
        # The start gates' clients exist from the start: a Fast DDS server drops a reply
        # (rclpy warns "failed to send response (timeout)") when it has not matched the
        # client's reply reader within 100 ms of the request, and a client created just
        # before its call loses that race on a loaded machine (CI: /source/fvi/run, no
        # reply in 30 s). Created here, they are discovered while the graph comes up.
        self.gates = {
            name: self.node.create_client(wire.RUN.msg_type, name) for name in GATE_SERVICES
        }
        self.experiment_json = experiment_json
        self.experiment_pub = self.node.publish_on(wire.EXPERIMENT)
        self.experiment_pub.publish(wire.EXPERIMENT.msg_type(data=experiment_json))

    def _on_error(self, exc):
        # after BackgroundNode's log line: end the launch with it (one line)
        self.problems.append(f"the launch monitor failed: {exc}")
        self._changed()

    def _changed(self):
        self.changed.set()
        if self.notify is not None:
            self.notify()

    def publish_gate(self, started_ns: int) -> None:
        """Publish /cst_ros/experiment again with the start gate's time: what a publisher
        sent before it (a joint_states stream) cannot be expected in the bag in full."""
        data = wire.decode_experiment(self.experiment_json)
        data["started_ns"] = started_ns
        self.experiment_pub.publish(wire.encode_json(data))

    def wait_recorded(
        self,
        timeout: float,
        recorder: str = RECORDER,
        abort: Callable | None = None,
        nodes: Iterable[str] = (),
    ) -> list[str]:
        """Wait until the recorder subscribes to every published topic; the ones it misses.

        The topics are the graph's as this process sees it and every topic the ``nodes``
        report publishing on (/cst_ros/sent; their reports are waited for): a topic this
        process has not discovered yet is waited for too (a soak run lost the first 11
        model replies of a simulator whose reply topic the graph view still lacked)."""
        nodes = list(nodes)
        deadline = time.monotonic() + timeout
        while True:
            topics = {
                t
                for t, _ in self.node.get_topic_names_and_types()
                if self.node.count_publishers(t)
            }
            missing = []
            for name in nodes:
                if name in self.matched:
                    topics.update(self.matched[name])
                else:
                    missing.append(f"{name}: no report yet")
            missing += [
                t
                for t in sorted(topics)
                if recorder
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

    def publish_status(self, state: str, reason: str = "", nodes: Iterable[str] = ()) -> None:
        """This launch's part of the run on /cst_ros/launch_status (several hosts)."""
        self.status_pub.publish(
            wire.encode_launch_status(
                self.run_id, self.node.get_fully_qualified_name(), "lead", state, reason, nodes
            )
        )

    def watch_graph(self, names: Iterable[str]) -> bool:
        """A problem if one of ``names`` (nodes on other hosts) has left the ROS graph,
        which DDS tells when they end or when their participant's lease expires (a frozen
        process, a host gone: ``network.LEASE_SECONDS``); looked at once a second;
        False while all are there."""
        gone = self._graph.gone(names)
        if gone:
            self.problems.append(
                f"{', '.join(gone)} left the ROS graph (no DDS announcement for "
                f"{LEASE_SECONDS} s: frozen, their host unreachable, or ended without a word)"
            )
        return bool(gone)

    def wait_final(self, names: Iterable[str], timeout: float) -> list[str]:
        """Wait until the final counts of ``names`` arrived; the ones still missing."""
        deadline = time.monotonic() + timeout
        while True:
            missing = sorted(set(names) - self.final)
            if not missing or time.monotonic() > deadline:
                return missing
            self.changed.wait(0.05)
            self.changed.clear()

    def wait_matched(
        self, nodes: Iterable[str], timeout: float, abort: Callable | None = None
    ) -> list[str]:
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

    def start_run(self, timeout: float = 30.0, abort: Callable | None = None) -> None:
        """Call the gated nodes' start services (std_srvs/Trigger); ``abort()`` (a reason
        or None) is checked while waiting, so a process that dies ends the wait at once."""
        Trigger = wire.RUN.msg_type  # noqa: N806 - the service class

        def check():
            reason = abort() if abort else None
            if reason:
                raise LaunchError(reason)

        for name, client in self.gates.items():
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
            if not done.is_set():
                raise LaunchError(f"{name} did not start: no reply within {timeout:g} s")
            if not future.result().success:
                raise LaunchError(f"{name} did not start: {future.result().message}")

    def _on_result(self, key, topic, msg):
        try:
            result = wire.decode_json_object(msg, "result")
        except ValueError as exc:
            self.problems.append(f"{topic}: unreadable result ({exc})")
        else:
            if result.get("run_id") != self.run_id:
                self._foreign(
                    f"{topic}: a result of run {result.get('run_id')!r}, not of this run "
                    f"{self.run_id!r}: another launch shares ROS_DOMAIN_ID "
                    f"{os.environ.get('ROS_DOMAIN_ID')}"
                )
            elif "error" in result:
                self.problems.append(f"{topic}: the run failed: {result['error']}")
            else:
                self.results[key] = result
                self.say(f"  {key:<12} done")
        self._changed()

    def _foreign(self, line: str) -> None:
        self.foreign.append(line)
        self.problems.append(line)

    def _on_progress(self, mode, msg):
        # one line per Algorithm 4 round of each arm; a malformed one is not the run's
        # problem (the node's own record of it is in the bag), so it is only skipped
        try:
            p = wire.decode_json_object(msg, "progress")
            line = (
                f"  {mode:<12} round {int(p['outer'])}: {int(p['backups'])} backups, "
                f"max|dPsi| {float(p['delta']):.3g}, {float(p['seconds']):.1f} s"
            )
        except (ValueError, KeyError, TypeError):
            return
        self.say(line)

    def _on_drive(self, msg):
        result = wire.decode_json_object(msg, "drive")
        if result.get("run_id") != self.run_id:
            self._foreign(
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
                self._foreign(
                    f"{topic}: diagnostics of run {values.get('run_id')!r}, "
                    f"not of this run {self.run_id!r}: another launch shares "
                    f"ROS_DOMAIN_ID {os.environ.get('ROS_DOMAIN_ID')}"
                )
            elif wire.diagnostics_error(msg) is not None:
                # a stage that failed on its complete inputs (the mapper's transitions, the
                # transfer node's chi, pi1* and tasks) with the run's read-only parameters
                # fails again on a retry, and nothing in a launch changes them or calls the
                # node's retry service: the run ends here, not at its timeout (the node
                # itself stays retryable for whoever runs it by hand)
                reason = wire.diagnostics_error(msg).split("; call ~/")[0]
                self.problems.append(f"{topic}: {reason}")
            else:
                first = key not in self.diagnostics
                self.diagnostics[key] = values
                if first:
                    self.say(_stage_line(key, values))
        self._changed()

    def close(self, prompt: bool = False) -> None:
        report_final_and_close(self.background, self.reporter, prompt)

    def context_ok(self) -> bool:
        return self.background.context.ok()


def _stage_line(key: str, values: dict) -> str:
    """The progress line of the mapper's (chi) or the transfer node's (pi_tr) diagnostics."""
    if key == "chi":
        return f"chi (Algorithm 2) learned: matched fraction {values.get('matched_fraction', '-')}"
    return f"pi_tr (Algorithm 3) built: accepted fraction {values.get('accepted_fraction', '-')}"
