"""controller_node: drives a task's live system with the best policy learned so far.

Subscribes (relative names: run it in the task's namespace, e.g. /target):
  joint_states       sensor_msgs/JointState: the task's state (the simulator's live system,
                     or any robot publishing the same view); one command per new state
  /pi_tr             Float64MultiArray, latched: pi_tr's pairs (parameter ``pi_tr_topic``)
  <node>/psi, <node>/result   latched, for each FVI node of ``candidates``
Publishes:
  commands           std_msgs/Float64MultiArray data = [u], u in the task's action set
  ~/drive            std_msgs/String, latched: JSON of a finished drive (``drive_seconds``
                     or ``drive_steps``)
  /diagnostics       the phase, acting policy, swaps, refusals by reason, commands,
                     deadline misses, latency
Calls:
  simulator/set_parameters  rcl_interfaces/SetParameters: the simulator's ``reset_seed``,
                     so that every leg of a drive starts from the same state
  simulator/reset    std_srvs/Trigger (``reset_service``): a drive leg's start state

Policies (``policy``, writable at run time): ``pi_tr`` (Algorithm 3's LWR on the latched
pairs, rebuilt here as the transfer node built it), ``fvi:<node>`` (the greedy policy of
that node's latched Psi on the task's own model, as evaluation rolls it out),
``file:<path>`` (a policy file of ``cst-ros policy export``, refused if it was made for
another task), ``best``: pi_tr at once, then the FVI policy with the highest evaluation
score so far (``cst_ros.core.closed_loop``).  New policies are built on the node's one
builder thread and swapped in on the executor thread, between two states.

One explicit state machine (``closed_loop.Phase``): COMMANDING (no drive), or WAITING ->
(STARTING -> DRIVING) per leg -> DONE.  Everything that publishes runs on the executor's
thread, so nothing is published after the executor stops (the final sent counts are
then exact); the builder thread only computes, and is joined when the node is destroyed.
"""

import gc
import json
import sys
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue, SetParametersResult
from rcl_interfaces.srv import SetParameters

from cst_ros.core import policy_file
from cst_ros.core.closed_loop import (
    Candidate,
    Deadlines,
    Drive,
    Phase,
    PolicySwitch,
    Refusals,
    act,
    check_box,
    leg_steps,
    policy_problem,
    state_from_joints,
)
from cst_ros.core.experiment import transferred_policy
from cst_ros.core.features import Features
from cst_ros.core.policies import GreedyPolicy
from cst_ros.core.systems import System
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

_RECENT = 50  # states (with their commands) kept to find a leg's start among them
_SERVICE_WAIT_S = 10.0  # how long a leg's start waits for the simulator's services


def load_policy_file(path: str, system: System) -> Candidate:
    """The policy of the policy file ``path`` as a candidate named ``file:<path>``;
    ValueError (one line) if it cannot be read or was made for another task than
    ``system`` (its own ``package.module:Class`` kind is the one a file may name)."""
    pf = policy_file.load_policy(path, allow_modules=(system.kind,))
    policy_file.check_task(pf, system)
    score = pf.provenance.get("score")
    return Candidate(f"file:{path}", policy_file.build_policy(pf, system), score)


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
        self.switch = PolicySwitch(o.policy)
        self.deadlines = Deadlines(self.system.dt)
        self.refusals = Refusals()
        self.log = ThrottledLog(self.get_logger())
        # the one thread the node owns besides the executor's: policy builds (an LWR fit
        # or a KD-tree takes tens of ms: not in a control period); joined in destroy_node
        self._builder = ThreadPoolExecutor(max_workers=1, thread_name_prefix="controller-build")
        self._built: dict[str, Candidate] = {}  # every policy built, by name, in order
        self._results: dict[str, dict] = {}  # FVI node -> its last result of this run
        self._psis: dict[str, tuple[str, np.ndarray]] = {}  # FVI node -> (features, psi)
        self._sources: set[str] = set()  # the policy sources subscribed: pi_tr, FVI nodes
        self._last_state_at = None  # monotonic time of the last accepted state
        self._last_stamp = None
        self._stale = False
        self._said_no_policy = False
        self._recent: deque = deque(maxlen=_RECENT)  # what _on_state handled, for a leg

        self.phase = Phase.WAITING if o.drives else Phase.COMMANDING
        self.drive: Drive | None = None
        self._start_requested = None  # monotonic time a leg's start was first asked for
        self._call = None  # the service call in flight (set_parameters or reset)
        self._seed_set = False
        self._start_timer = None  # polls the simulator's services while a leg starts
        self._pending_file = None  # a policy file read by the parameter check, to adopt

        self.cmd_pub = self.publish_on(COMMANDS)
        self._command = COMMANDS.msg_type(data=[0.0])
        self.drive_pub = self.publish_on(DRIVE)
        self.diag = self.diagnostics_on(CONTROLLER_DIAGNOSTICS, self.get_fully_qualified_name())
        # not subscribe(): _on_state takes the message info too, and checks what it gets
        self.create_subscription(
            JOINT_STATES.msg_type,
            JOINT_STATES.name,
            self._on_state,
            JOINT_STATES.profile(subscriber=True),
        )
        self._subscribe_for(o.policy)
        self.reset_client = self.create_client(RESET.msg_type, o.reset_service)
        simulator = o.reset_service.removesuffix("/reset")
        self.param_client = self.create_client(SetParameters, f"{simulator}/set_parameters")
        if o.policy.startswith("file:"):
            self._adopt(load_policy_file(o.policy[5:], self.system))  # ValueError: no start
        self.add_on_set_parameters_callback(self._check_policy_change)
        self.add_post_set_parameters_callback(self._on_params_set)
        # twice per stale limit: enough to say it within half a limit, not a timer per period
        self.create_timer(o.stale_periods * self.system.dt / 2, self._watch)
        self.create_timer(1.0, self._publish_diagnostics)
        # what exists now lives as long as the node: out of the cyclic collector's way, so
        # that a full collection does not stall a control period (tens of ms otherwise)
        gc.freeze()
        drive = ""
        if o.drives:
            steps = leg_steps(self.system, o.drive_seconds, o.drive_steps)
            whole = self.system.episodic and self.system.max_episode_steps is not None
            drive = (
                f"; will drive whole episodes (up to {steps} steps)"
                if whole
                else f"; will drive {steps} steps ({steps * self.system.dt:g} s) per leg"
            )
        self.get_logger().info(
            f"controller for the {role} task {system['kind']}: policy {o.policy}, "
            f"{1 / self.system.dt:g} Hz, commands on {self.cmd_pub.topic_name}{drive}"
        )

    # -- policies: built on the builder thread, adopted on the executor thread ----------
    def _subscribe_for(self, mode: str) -> None:
        """Subscribe to what the policies of ``mode`` are made from (once each)."""
        if (mode in ("best", "pi_tr")) and "pi_tr" not in self._sources:
            self._sources.add("pi_tr")
            self.subscribe(PI_TR, self._on_pi_tr, self.options.pi_tr_topic)
        nodes = list(self.options.candidates) if mode == "best" else []
        if mode.startswith("fvi:"):
            nodes.append(mode[4:])
        for node in nodes:
            if node in self._sources:
                continue
            self._sources.add(node)
            self.subscribe(PSI, lambda m, n=node: self._on_psi(n, m), f"{node}/psi")
            self.subscribe(RESULT, lambda m, n=node: self._on_result(n, m), f"{node}/result")

    @property
    def fvi_nodes(self) -> list[str]:
        """The FVI nodes whose policies the acting mode weighs."""
        mode = self.switch.mode
        if mode.startswith("fvi:"):
            return [mode[4:]]
        return list(self.options.candidates) if mode == "best" else []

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
        self._psis[node] = wire.decode_psi(msg)
        self._offer_fvi(node)

    def _on_result(self, node, msg):
        result = wire.decode_json_object(msg, "result")
        if self.run_id and result.get("run_id") != self.run_id:
            raise ValueError(f"a result of run {result.get('run_id')!r}, not of {self.run_id!r}")
        if "error" in result:
            raise ValueError(f"the run failed: {result['error']}; its policy is not used")
        if "psi_alg4" not in result:
            raise ValueError("not a target result (no psi_alg4)")
        self._results[node] = result
        self._offer_fvi(node)

    def _offer_fvi(self, node):
        psi, result = self._psis.get(node), self._results.get(node)
        score = None
        if result is not None and psi is not None:
            if not np.array_equal(np.asarray(result["psi_alg4"], dtype=float), psi[1]):
                return  # psi and result of different runs of the node: wait for the other
            score = float(result[f"alg4_{self.system.score_metric}"])
        if psi is None or (score is None and self.switch.mode == "best"):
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
            executor = self.executor
            if executor is not None:  # None: the node is being destroyed
                executor.create_task(self._adopt, Candidate(name, policy, score))

        self._builder.submit(work)

    def _adopt(self, candidate: Candidate) -> None:
        """Keep a built policy, and let it act if the mode takes it (executor thread)."""
        self._built[candidate.name] = candidate
        before = self.switch.current
        taken = self.switch.offer(candidate)
        gc.freeze()  # the new policy's arrays too
        if taken:
            self._said_swap(before, candidate)
        self._maybe_drive()

    def _said_swap(self, before, candidate):
        was = before.name if before is not None else "none"
        scored = f" (score {candidate.score:.4g})" if candidate.score is not None else ""
        self.get_logger().info(f"policy: {was} -> {candidate.name}{scored}")
        self._publish_diagnostics(f"swapped to {candidate.name}")

    def _check_policy_change(self, parameters):
        # a policy file is read here, so that a bad one is refused with its reason
        for p in parameters:
            if p.name != "policy":
                continue
            problem = policy_problem(p.value)
            if problem is None and p.value.startswith("file:"):
                try:
                    self._pending_file = load_policy_file(p.value[5:], self.system)
                except ValueError as exc:
                    problem = f"policy: {exc}"
            if problem:
                return SetParametersResult(successful=False, reason=problem)
        return SetParametersResult(successful=True)

    def _on_params_set(self, parameters):
        for p in parameters:
            if p.name == "policy" and p.value != self.switch.mode:
                self._set_policy(p.value)

    def _set_policy(self, mode: str) -> None:
        """Act with the policies of ``mode`` from the next state on (a drive's legs stay
        the ones it started with)."""
        before = self.switch.current
        self.switch, old = PolicySwitch(mode), self.switch
        self.switch.swaps = old.swaps
        self._subscribe_for(mode)
        if mode.startswith("file:"):
            self._built[mode] = self._pending_file
        for candidate in list(self._built.values()):
            if self.switch.wants(candidate.name):
                self.switch.offer(candidate)
        for node in self.fvi_nodes:  # an unscored Psi acts in an fvi:<node> mode
            if f"fvi:{node}" not in self._built:
                self._offer_fvi(node)
        self.get_logger().info(
            f"policy parameter: {old.mode} -> {mode}; acting: "
            f"{self.switch.current.name if self.switch.current else 'none yet'}"
        )
        if self.switch.current is not before and self.switch.current is not None:
            self.switch.swaps += 1
            self._publish_diagnostics(f"swapped to {self.switch.current.name}")

    def _final_policy(self) -> bool:
        """Whether the acting policy is the one to drive with."""
        cur = self.switch.current
        if cur is None:
            return False
        if self.switch.mode != "best":
            return True
        return all(f"fvi:{n}" in self.switch.seen for n in self.fvi_nodes)

    # -- control --------------------------------------------------------------------------
    def _acting(self) -> Candidate | None:
        # a leg's policy from its start on: the start state's command is the leg's own
        if self.phase in (Phase.STARTING, Phase.DRIVING):
            return self.drive.candidates[len(self.drive.reports)]
        if self.phase is Phase.DONE:
            return None
        return self.switch.current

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
            self.refusals.add("stamp")
            self.log.error(
                "joint_states#stamp",
                f"joint_states: rejected: stamp {stamp} not after the last one "
                f"{self._last_stamp} (a repeat?); no command",
            )
            return
        self._last_stamp = stamp
        try:
            state = state_from_joints(
                self.system, msg.name, msg.position, msg.velocity, msg.effort
            )
        except ValueError as exc:  # not a state of the task at all
            self.refusals.add("view")
            self.log.error("joint_states", f"joint_states: rejected: {exc}; no command")
            return
        refused = None
        try:
            check_box(self.system, state, self.options.box_margin)
        except ValueError as exc:  # a real state, refused: a drive still records it
            refused = "box"
            self.refusals.add(refused)
            self.log.error("joint_states", f"joint_states: rejected: {exc}; no command")
        effort = self._effort(msg)
        current = self._acting()
        action = latency = None
        if refused is None and current is not None:
            try:
                action = act(current.policy, self.system, state)
            except ValueError as exc:
                refused = "action"
                self.refusals.add(refused)
                self.log.error("action", f"{current.name}: {exc}; no command")
            else:
                self._command.data[0] = action  # one message, reused: less to allocate
                self.cmd_pub.publish(self._command)
                latency = (time.time_ns() - received_ns) * 1e-9
                self.deadlines.add(latency)
        elif current is None and self.phase is not Phase.DONE and not self._said_no_policy:
            self._said_no_policy = True
            self.get_logger().info("no policy yet: not commanding")
        step = (state, action, effort, stamp, latency, refused)
        self._recent.append(step)
        if self.phase is Phase.DRIVING and self.drive.leg.add(*step):
            self._leg_done()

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

    # -- a drive: WAITING -> (STARTING -> DRIVING) per leg -> DONE ---------------------
    def _maybe_drive(self):
        if self.phase is not Phase.WAITING or not self._final_policy():
            return
        final = self.switch.current
        # best drives pi_tr first, then the final policy: what transfer gave at once
        # next to what learning made of it
        first = self._built.get("pi_tr")
        legs = [first] if self.switch.mode == "best" and first and final.name != "pi_tr" else []
        o = self.options
        self.drive = Drive(
            self.system, [*legs, final], leg_steps(self.system, o.drive_seconds, o.drive_steps)
        )
        self._begin_start()

    def _begin_start(self):
        self.phase = Phase.STARTING
        self._start_requested = time.monotonic()
        if self._start_timer is None:
            self._start_timer = self.create_timer(0.2, self._try_start)
        self._try_start()

    def _try_start(self):
        """STARTING: set the simulator's reset_seed once, then ask ~/reset for the start."""
        if self.phase is not Phase.STARTING or self._call is not None:
            return
        client = self.reset_client if self._seed_set else self.param_client
        if not client.service_is_ready():
            if time.monotonic() - self._start_requested > _SERVICE_WAIT_S:
                self._end_drive(error=f"{client.srv_name}: no such service")
            return
        if self._seed_set:
            # the start comes after this request: a state before it is none of the leg's
            # (every leg starts from the same state, so the last leg's start is in there)
            self._recent.clear()
            self._call = client.call_async(RESET.msg_type.Request())
            self._call.add_done_callback(self._on_reset)
            return
        seed = self.options.drive_start_seed
        value = ParameterValue(
            type=ParameterType.PARAMETER_INTEGER,
            integer_value=self.config.seed if seed < 0 else seed,
        )
        request = SetParameters.Request(parameters=[Parameter(name="reset_seed", value=value)])
        self._call = client.call_async(request)
        self._call.add_done_callback(self._on_seed_set)

    def _on_seed_set(self, future):
        self._call = None
        results = getattr(future.result(), "results", None)
        if not results or not results[0].successful:
            reason = results[0].reason if results else "no reply"
            self._end_drive(error=f"{self.param_client.srv_name}: reset_seed refused: {reason}")
            return
        self._seed_set = True
        self._try_start()

    def _on_reset(self, future):
        self._call = None
        resp = future.result()
        if resp is None or not resp.success:
            self._end_drive(error=f"reset failed: {getattr(resp, 'message', 'no reply')}")
            return
        try:  # "state reset to [x1, ...]" (the simulator's reply: the exact floats)
            start = np.array(json.loads(resp.message.removeprefix("state reset to ")), float)
            if start.shape != (self.system.state_dim,):
                raise ValueError(f"{self.system.state_dim} values expected")
            leg = self.drive.begin_leg(start)
        except ValueError as exc:
            self._end_drive(error=f"reset reply {resp.message[:80]!r}: no start state ({exc})")
            return
        self.phase = Phase.DRIVING
        self.get_logger().info(
            f"drive: up to {leg.steps} steps ({leg.steps * self.system.dt:g} s) from "
            f"{start.tolist()} with {leg.candidate.name}"
        )
        # the start state may have come before the reply: take it and what followed
        for step in list(self._recent):
            if leg.add(*step):
                self._leg_done()
                return

    def _leg_done(self):
        report = self.drive.end_leg()
        ended = f" ({report['episode_end']})" if report["episode_end"] else ""
        self.get_logger().info(
            f"closed loop: {report['steps']} steps with {report['policy']}{ended}: return "
            f"{report['return']:.4g}, final-state reward {report['final_reward']:.4g}"
        )
        if self.drive.finished:
            self._end_drive()
        else:
            self._begin_start()

    def _end_drive(self, error=None):
        self.phase = Phase.DONE
        if self._start_timer is not None:
            self._start_timer.cancel()
        out = {"run_id": self.run_id, "controller": self.get_fully_qualified_name()}
        if error:
            out["error"] = error
            self.get_logger().error(f"drive failed: {error}")
        else:
            out = self.drive.report(**out, refused_run=dict(self.refusals.by_reason))
        self.drive_pub.publish(wire.encode_json(out))
        self._publish_diagnostics("drive done")

    # -- diagnostics ------------------------------------------------------------------------
    def _publish_diagnostics(self, message="running"):
        cur = self._acting()
        values = {
            "phase": self.phase.value,
            "policy": cur.name if cur is not None else "none",
            "score": "" if cur is None or cur.score is None else f"{cur.score:.6g}",
            "swaps": self.switch.swaps,
            "refused_states": self.refusals.total,
            **{f"refused_{r}": n for r, n in self.refusals.by_reason.items()},
            "stale": self._stale,
            **self.deadlines.summary(),
        }
        self.diag.publish(message, values)

    def destroy_node(self) -> None:
        self._builder.shutdown(wait=True, cancel_futures=True)
        return super().destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(ControllerNode, argv)


if __name__ == "__main__":
    sys.exit(main())
