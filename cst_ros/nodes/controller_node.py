"""controller_node: drives a task's live system with the best policy learned so far.

Subscribes (relative names: run it in the task's namespace, e.g. /target):
  joint_states       sensor_msgs/JointState: the task's state (the simulator's live system,
                     or any robot publishing the same view); one command per new state
  /pi_tr             Float64MultiArray, latched: pi_tr's pairs (parameter ``pi_tr_topic``)
  <node>/psi, <node>/result   latched, for each FVI node of ``candidates``
Publishes:
  commands           std_msgs/Float64MultiArray data = [u], u in the task's action set
  ~/drive            std_msgs/String, latched: JSON of a finished drive (``drive_seconds``)
  /diagnostics       the acting policy, swaps, commands, deadline misses, latency
Calls:
  simulator/reset    std_srvs/Trigger (``reset_service``): a drive's start state

Policies (``policy``): ``pi_tr`` (Algorithm 3's LWR on the latched pairs, rebuilt here as
the transfer node built it), ``fvi:<node>`` (the greedy policy of that node's latched Psi
on the task's own model, as evaluation rolls it out), ``best``: pi_tr at once, then the FVI
policy with the highest evaluation score so far (``cst_ros.core.closed_loop``).  New
policies are built off the executor thread and swapped in between two states.
"""

import gc
import json
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence

import numpy as np
from rclpy.executors import ExternalShutdownException, ShutdownException, SingleThreadedExecutor

from cst_ros.core.closed_loop import (
    Candidate,
    Deadlines,
    PolicySwitch,
    act,
    check_box,
    closed_loop_summary,
    state_from_joints,
)
from cst_ros.core.experiment import transferred_policy
from cst_ros.core.features import Features
from cst_ros.core.policies import GreedyPolicy
from cst_ros.core.tasks import make_system
from cst_ros.nodes.common import TASK_CONFIGS, declare_experiment
from cst_ros.nodes.options import ControllerOptions
from cst_ros.ros import messages as wire
from cst_ros.ros.messages import (
    COMMANDS,
    CONTROLLER_DIAGNOSTICS,
    DRIVE,
    JOINT_STATES,
    PI_TR,
    PSI,
    RESET,
    RESULT,
)
from cst_ros.ros.node import CstNode
from cst_ros.ros.params import declare_section, declare_system
from cst_ros.ros.runner import run_node
from cst_ros.ros.throttle import ThrottledLog

_RECENT = 50  # states (with their commands) kept to find a drive's start among them


class ControllerNode(CstNode):
    OPTIONS = (ControllerOptions,)  # its own parameters, for --help (cst_ros.ros.usage)

    def __init__(self):
        super().__init__("controller")
        self.options = o = declare_section(self, ControllerOptions)
        role = o.role
        system = declare_system(self, f"{role}.system.", TASK_CONFIGS[role]().system["kind"])
        self.config, self.run_id = declare_experiment(
            self, ("transfer",), tasks={role: ("subspace", "features")}, systems={role: system}
        )
        self.system = make_system(**system)
        self.switch = PolicySwitch(o.policy)  # validates the parameter
        self.deadlines = Deadlines(self.system.dt)
        self.log = ThrottledLog(self.get_logger())
        self._lock = threading.Lock()  # switch and trajectory: executor vs builder threads
        self._results: dict[str, dict] = {}  # FVI node -> its last result of this run
        self._psis: dict[str, tuple[str, np.ndarray]] = {}  # FVI node -> (features, psi)
        self._last_state_at = None  # monotonic time of the last accepted state
        self._last_stamp = None
        self._stale = False
        self._said_no_policy = False
        self.refused = 0
        self._recent: deque = deque(maxlen=_RECENT)  # (state, action or None, effort, stamp)
        self._drive = None  # the drive under way: dict, or "done"
        self._pi_tr_candidate = None
        self._control_stop = threading.Event()

        # The control loop (joint_states in, commands out) has a hidden node and executor
        # of its own, on its own thread: a wait set of one subscription wakes faster than
        # the node's ~20 entities (parameter services, policy topics, timers). Names are
        # resolved here, remaps included; the hidden node takes no global arguments (a
        # `-r __node:=...` would rename it too).
        self._control = CstNode(
            f"_{self.get_name()}_control",
            namespace=self.get_namespace(),
            context=self.context,
            use_global_arguments=False,
            start_parameter_services=False,
        )
        self.cmd_pub = self._control.publish_on(COMMANDS, self.resolve_topic_name(COMMANDS.name))
        self._command = COMMANDS.msg_type(data=[0.0])
        self.drive_pub = self.publish_on(DRIVE)
        self.diag = self.diagnostics_on(CONTROLLER_DIAGNOSTICS, self.get_fully_qualified_name())
        # not subscribe(): _on_state takes the message info too, and checks what it gets
        self._control.create_subscription(
            JOINT_STATES.msg_type,
            self.resolve_topic_name(JOINT_STATES.name),
            self._on_state,
            JOINT_STATES.profile(subscriber=True),
        )
        self._control_executor = SingleThreadedExecutor(context=self.context)
        self._control_executor.add_node(self._control)
        self._control_thread = threading.Thread(
            target=self._spin_control, name="control", daemon=True
        )
        self._control_thread.start()
        if self.switch.wants("pi_tr"):
            self.subscribe(PI_TR, self._on_pi_tr, o.pi_tr_topic)
        self.fvi_nodes = [n for n in o.candidates if self.switch.wants(f"fvi:{n}")]
        if o.policy.startswith("fvi:") and o.policy[4:] not in self.fvi_nodes:
            self.fvi_nodes.append(o.policy[4:])
        for node in self.fvi_nodes:
            psi_topic, result_topic = f"{node}/psi", f"{node}/result"
            self.subscribe(PSI, lambda m, n=node: self._on_psi(n, m), psi_topic)
            self.subscribe(RESULT, lambda m, n=node: self._on_result(n, m), result_topic)
        self.reset_client = self.create_client(RESET.msg_type, o.reset_service)
        # twice per stale limit: enough to say it within half a limit, not a timer per period
        self.create_timer(o.stale_periods * self.system.dt / 2, self._watch)
        self.create_timer(1.0, self._publish_diagnostics)
        # what exists now lives as long as the node: out of the cyclic collector's way, so
        # that a full collection does not stall a control period (tens of ms otherwise)
        gc.freeze()
        self.get_logger().info(
            f"controller for the {role} task {system['kind']}: policy {o.policy}, "
            f"{1 / self.system.dt:g} Hz, commands on {self.cmd_pub.topic_name}"
            + (f"; will drive {o.drive_seconds:g} s" if o.drive_seconds else "")
        )

    # -- policies (built on a thread of their own, swapped under the lock) ----------------
    def _on_pi_tr(self, msg):
        d = self.system.state_dim
        rows = wire.decode_pi_tr(
            msg, {"state_names": self.system.state_names, "actions": self.system.actions.tolist()}
        )
        self._build("pi_tr", None, lambda: self._pi_tr(rows[:, :d], rows[:, d]))

    def _pi_tr(self, S, a):
        # the transfer node's estimator on its pairs: the same LWR, so the same actions
        return transferred_policy(self.config).fit_pairs(
            S, a, self.system.actions, self.system.space()
        )

    def _on_psi(self, node, msg):
        features, psi = wire.decode_psi(msg)
        with self._lock:
            self._psis[node] = (features, psi)
        self._offer_fvi(node)

    def _on_result(self, node, msg):
        result = wire.decode_json_object(msg, "result")
        if self.run_id and result.get("run_id") != self.run_id:
            raise ValueError(f"a result of run {result.get('run_id')!r}, not of {self.run_id!r}")
        if "error" in result:
            raise ValueError(f"the run failed: {result['error']}; its policy is not used")
        if "psi_alg4" not in result:
            raise ValueError("not a target result (no psi_alg4)")
        with self._lock:
            self._results[node] = result
        self._offer_fvi(node)

    def _offer_fvi(self, node):
        with self._lock:
            psi, result = self._psis.get(node), self._results.get(node)
        score = None
        if result is not None and psi is not None:
            if not np.array_equal(np.asarray(result["psi_alg4"], dtype=float), psi[1]):
                return  # psi and result of different runs of the node: wait for the other
            score = float(result[f"alg4_{self.system.score_metric}"])
        if psi is None or (score is None and self.options.policy == "best"):
            return  # best weighs only scored policies
        features, weights = psi
        self._build(f"fvi:{node}", score, lambda: self._greedy(features, weights))

    def _greedy(self, features, psi):
        phi = Features.for_system(features, self.system)
        return GreedyPolicy(self.system, phi, psi, self.config.gamma)

    def _build(self, name, score, make):
        def work():
            try:
                policy = make()
                # first calls are slow (lazy imports, KD-tree and BLAS set-up: up to tens
                # of ms, measured as missed periods): make them here, not in a period
                centre = (self.system.state_low + self.system.state_high) / 2
                for _ in range(3):
                    act(policy, self.system, centre)
            except Exception as exc:  # noqa: BLE001 - a bad input is one line, not a crash
                self.log.error(name, f"{name}: cannot build the policy: {exc}")
                return
            with self._lock:
                before = self.switch.current
                candidate = Candidate(name, policy, score)
                if name == "pi_tr":
                    self._pi_tr_candidate = candidate  # a drive's first leg in best mode
                taken = self.switch.offer(candidate)
            gc.freeze()  # the new policy's arrays too
            if taken:
                was = before.name if before is not None else "none"
                scored = f" (score {score:.4g})" if score is not None else ""
                self.get_logger().info(f"policy: {was} -> {name}{scored}")
                self._publish_diagnostics(f"swapped to {name}")
            self._maybe_drive()

        threading.Thread(target=work, name=f"build-{name}", daemon=True).start()

    def _final_policy(self) -> bool:
        """Whether the acting policy is the one to drive with."""
        cur = self.switch.current
        if cur is None:
            return False
        if self.options.policy != "best":
            return True
        return all(f"fvi:{n}" in self.switch.seen for n in self.fvi_nodes)

    # -- control --------------------------------------------------------------------------
    def _on_state(self, msg, info):
        # latency counts from the middleware's reception (the executor's wait included),
        # on the system clock as the middleware stamps it
        received_ns = info["received_timestamp"] or time.time_ns()
        self._last_state_at = time.monotonic()  # staleness is about states arriving at all
        if self._stale:
            self._stale = False
            self.get_logger().info("joint_states are back: commanding again")
        stamp = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        if self._last_stamp is not None and stamp <= self._last_stamp:
            self.refused += 1
            self.log.error(
                "joint_states#stamp",
                f"joint_states: rejected: stamp {stamp} not after the last one "
                f"{self._last_stamp} (a repeat?); no command",
            )
            return
        self._last_stamp = stamp
        try:
            state = state_from_joints(self.system, msg.name, msg.position, msg.velocity)
        except ValueError as exc:  # not a state of the task at all
            self.refused += 1
            self.log.error("joint_states", f"joint_states: rejected: {exc}; no command")
            return
        refused = None
        try:
            check_box(self.system, state, self.options.box_margin)
        except ValueError as exc:  # a real state, refused: a drive still records it
            refused = str(exc)
            self.refused += 1
            self.log.error("joint_states", f"joint_states: rejected: {exc}; no command")
        effort = self._effort(msg)
        with self._lock:
            drive = self._drive
            leg = drive.get("leg") if isinstance(drive, dict) else None
            current = leg["policy"] if leg is not None else self.switch.current
        action = latency = None
        if refused is None and drive != "done" and current is not None:
            try:
                action = act(current.policy, self.system, state)
            except ValueError as exc:
                self.log.error("action", f"{current.name}: {exc}; no command")
            else:
                self._command.data[0] = action  # one message, reused: less to allocate
                self.cmd_pub.publish(self._command)
                latency = (time.time_ns() - received_ns) * 1e-9
                self.deadlines.add(latency)
        elif current is None and not self._said_no_policy:
            self._said_no_policy = True
            self.get_logger().info("no policy yet: not commanding")
        with self._lock:
            self._recent.append((state, action, effort, stamp, latency))
            if leg is not None and leg["started"]:
                self._drive_step(leg, state, action, effort, stamp, latency)

    def _effort(self, msg):
        # the command the plant applied in the step that led to this state
        try:
            return float(msg.effort[list(msg.name).index(self.system.actuated_joint)])
        except (ValueError, IndexError):
            return float("nan")

    def _watch(self):
        at = self._last_state_at
        limit = self.options.stale_periods * self.system.dt
        if at is not None and not self._stale and time.monotonic() - at > limit:
            self._stale = True
            self.get_logger().warning(
                f"joint_states stale for more than {self.options.stale_periods:g} periods "
                f"({limit:g} s): not commanding until they come back"
            )

    # -- a drive: per leg reset, command for drive_seconds; then report ------------------
    def _maybe_drive(self):
        if not self.options.drive_seconds:
            return
        with self._lock:
            if self._drive is not None or not self._final_policy():
                return
            final = self.switch.current
            # best drives pi_tr first, then the final policy: what transfer gave at once
            # next to what learning made of it
            legs = (
                [self._pi_tr_candidate]
                if (
                    self.options.policy == "best"
                    and self._pi_tr_candidate is not None
                    and final.name != "pi_tr"
                )
                else []
            )
            self._drive = {"legs": [*legs, final], "done": [], "leg": None}
        self._next_leg()

    def _next_leg(self):
        with self._lock:
            d = self._drive
            if len(d["done"]) == len(d["legs"]):
                finished = True
            else:
                finished = False
                steps = max(1, int(round(self.options.drive_seconds / self.system.dt)))
                d["leg"] = {
                    "policy": d["legs"][len(d["done"])],
                    "started": False,
                    "steps": steps,
                    "states": [],
                    "actions": [],
                    "efforts": [],
                    "deadlines": Deadlines(self.system.dt),
                }
        if finished:
            self._end_drive()
            return
        if not self.reset_client.wait_for_service(timeout_sec=10.0):
            self._end_drive(error=f"{self.reset_client.srv_name}: no such service")
            return
        self.reset_client.call_async(RESET.msg_type.Request()).add_done_callback(self._on_reset)

    def _on_reset(self, future):
        resp = future.result()
        if resp is None or not resp.success:
            self._end_drive(error=f"reset failed: {getattr(resp, 'message', 'no reply')}")
            return
        try:  # "state reset to [x1, ...]" (the simulator's reply: the exact floats)
            start = np.array(json.loads(resp.message.removeprefix("state reset to ")), float)
            if start.shape != (self.system.state_dim,):
                raise ValueError(f"{self.system.state_dim} values expected")
        except ValueError as exc:
            self._end_drive(error=f"reset reply {resp.message[:80]!r}: no start state ({exc})")
            return
        with self._lock:
            leg = self._drive["leg"]
            leg["start"] = start.ravel()
            leg["started"] = True
            # the start state may have come before the reply: take it and what followed
            for state, action, effort, stamp, latency in list(self._recent):
                self._drive_step(leg, state, action, effort, stamp, latency)
        self.get_logger().info(
            f"drive: {leg['steps']} steps ({self.options.drive_seconds:g} s) from "
            f"{start.ravel().tolist()} with {leg['policy'].name}"
        )

    def _drive_step(self, leg, state, action, effort, stamp, latency):
        # under self._lock
        if not leg["states"]:
            if not np.array_equal(state, leg["start"]):
                return  # a state from before the reset
            leg["stamp"] = stamp
        if len(leg["states"]) > leg["steps"]:
            return  # the leg is complete; its end is on its way
        leg["states"].append(state)
        leg["efforts"].append(effort)
        if len(leg["states"]) > leg["steps"]:
            threading.Thread(target=self._leg_done, daemon=True).start()
            return
        leg["actions"].append(action)
        if latency is not None:
            leg["deadlines"].add(latency)

    def _leg_done(self):
        with self._lock:
            d = self._drive
            leg, d["leg"] = d["leg"], None
        actions = np.array([np.nan if a is None else a for a in leg["actions"]])
        states = np.array(leg["states"])
        summary = closed_loop_summary(self.system, states, actions)
        out = {
            **summary,
            "policy": leg["policy"].name,
            "score": leg["policy"].score,
            "seconds": summary["steps"] * self.system.dt,
            "start": leg["start"].tolist(),
            "start_stamp": list(leg["stamp"]),
            "not_commanded": int(np.isnan(actions).sum()),
            # the plant applied a command other than the policy's for the state before (a
            # command that came after the plant's step: it stepped with the previous one)
            "applied_late": int(
                np.sum((np.array(leg["efforts"][1:]) != actions) & ~np.isnan(actions))
            ),
            "states": states.tolist(),
            "actions": actions.tolist(),
            **leg["deadlines"].summary(),
        }
        self.get_logger().info(
            f"closed loop: {summary['steps']} steps with {out['policy']}: return "
            f"{summary['return']:.4g}, final-state reward {summary['final_reward']:.4g}"
        )
        with self._lock:
            d["done"].append(out)
        self._next_leg()

    def _end_drive(self, error=None):
        with self._lock:
            d, self._drive = self._drive, "done"
        out = {"run_id": self.run_id, "controller": self.get_fully_qualified_name()}
        if error:
            out["error"] = error
            self.get_logger().error(f"drive failed: {error}")
        else:
            # the final policy's leg on top; every leg (pi_tr first) under "legs"
            out.update({k: v for k, v in d["done"][-1].items() if k not in ("states", "actions")})
            out["legs"] = d["done"]
        self.drive_pub.publish(wire.encode_json(out))
        self._publish_diagnostics("drive done")

    # -- diagnostics ------------------------------------------------------------------------
    def _publish_diagnostics(self, message="running"):
        with self._lock:
            cur = self.switch.current
            values = {
                "policy": cur.name if cur is not None else "none",
                "score": "" if cur is None or cur.score is None else f"{cur.score:.6g}",
                "swaps": self.switch.swaps,
                "refused_states": self.refused,
                "stale": self._stale,
                **self.deadlines.summary(),
            }
        self.diag.publish(message, values)

    def _spin_control(self):
        try:
            while self.context.ok() and not self._control_stop.is_set():
                self._control_executor.spin_once(timeout_sec=0.1)
        except (ExternalShutdownException, ShutdownException):
            pass  # the context went away: the node is stopping

    def destroy_node(self) -> None:
        self._control_stop.set()
        self._control_thread.join(timeout=1.0)
        self._control_executor.shutdown(timeout_sec=0.5)
        self._control.destroy_node()
        return super().destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(ControllerNode, argv)


if __name__ == "__main__":
    sys.exit(main())
