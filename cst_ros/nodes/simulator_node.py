"""simulator_node: hosts one task (source or target) of an experiment.

Publishes (relative names, so run it in a namespace such as /source or /target):
  task_description  std_msgs/String, latched: JSON of the task (names, units, actions...)
  transitions       std_msgs/Float64MultiArray, latched (all batches): n random
                    transitions, rows [s (d), a (1), s' (d)], ``batch_size`` rows a message
  joint_states      sensor_msgs/JointState at 1/dt Hz while ``live`` (ros2_control style)
Subscribes:
  commands          std_msgs/Float64MultiArray, data = [force]: the live system's input
Serves:
  model/request -> model/reply   rows [s, a] -> [s', r(s, a, s')] (cst_ros.ros.rpc layout;
                                 r = R(s) for the paper's tasks)
  rollout/request -> rollout/reply  a greedy policy's roll-out from start states, run
                                 here where the model is (noise-free tasks; one request
                                 instead of one model query per step)
  ~/reset                        std_srvs/Trigger: a new live start state (the next draw, or
                                 the one of ``reset_seed``), published on joint_states at
                                 once; the next step a period later
  ~/publish_transitions          std_srvs/Trigger: publish the transition set again
"""

import dataclasses
import sys
from collections.abc import Sequence

import numpy as np

from cst_ros.core import experiment
from cst_ros.core.closed_loop import joint_view, reset_start
from cst_ros.core.config import count_problem
from cst_ros.core.evaluation import rollout_rewards
from cst_ros.core.features import Features
from cst_ros.core.policies import (
    GreedyPolicy,
    greedy_rollout_successors,
    paper_form,
    rollout,
)
from cst_ros.core.tasks import make_system
from cst_ros.nodes.common import TASK_CONFIGS, declare_experiment
from cst_ros.nodes.options import SimulatorOptions
from cst_ros.ros import messages as wire
from cst_ros.ros.arrays import joint_state_msg
from cst_ros.ros.messages import (
    COMMANDS,
    JOINT_STATES,
    MODEL,
    PUBLISH_TRANSITIONS,
    RESET,
    ROLLOUT,
    TASK_DESCRIPTION,
    TRANSITIONS,
)
from cst_ros.ros.node import CstNode
from cst_ros.ros.params import declare_section, declare_system
from cst_ros.ros.rpc import serve
from cst_ros.ros.runner import run_node

_MAX_BATCHES = 1000  # transient-local history: every batch of a run reaches late joiners


class SimulatorNode(CstNode):
    OPTIONS = (SimulatorOptions,)  # its own parameters, for --help (cst_ros.ros.usage)

    def __init__(self):
        super().__init__("simulator")
        self.options = declare_section(self, SimulatorOptions)
        role = self.role = self.options.role
        o = self.options
        system = declare_system(self, f"{role}.system.", TASK_CONFIGS[role]().system["kind"])
        kind = system["kind"]
        self.config, self.run_id = declare_experiment(
            self, tasks={role: ("subspace", "features")}, systems={role: system}
        )
        self.system = make_system(**system)
        if role == "target":  # the graph's requests of this task (the sample limit)
            problem = count_problem("samples", self.config.samples, role, self.system.n_actions)
            if problem:
                raise ValueError(problem)
        self.task = getattr(self.config, role)
        self.space = self.system.space(self.task.subspace)  # validates names

        self.desc_pub = self.publish_on(TASK_DESCRIPTION)
        self.desc_pub.publish(wire.encode_task_description(self.description()))

        n = o.n_transitions or self.config.samples
        S, A, Sn = self.system.sample_transitions(
            experiment.chi_stream(self.config.seed, self.config.samples, role), n
        )
        self.transitions = np.concatenate([S, A[:, None], Sn], axis=1)
        bs = o.batch_size
        depth = -(-n // bs)
        if depth > _MAX_BATCHES:
            self.get_logger().warning(
                f"{depth} transition batches exceed the latched history of {_MAX_BATCHES}: a "
                f"subscriber that joins late misses the first ones; raise batch_size"
            )
            depth = _MAX_BATCHES
        self.trans_pub = self.publish_on(TRANSITIONS, depth=depth)
        started = o.publish_transitions and o.autostart
        self._next_row = 0 if started else n
        self._published = started
        self.trans_timer = self.create_timer(1.0 / o.publish_rate, self._publish_batch)

        self.add_post_set_parameters_callback(self._on_params_set)
        self.model = serve(self, MODEL, self._model)
        self._features = {}  # feature set name -> Features of this system (built once)
        self.rollouts = serve(self, ROLLOUT, self._rollout, with_tags=True)
        self.trigger(RESET, self._reset)
        self.trigger(PUBLISH_TRANSITIONS, self._republish)

        self.live_rng = np.random.default_rng(self.config.seed)  # resets are reproducible
        self.reset_seed = o.reset_seed
        self.state = self.system.sample_start_states(self.live_rng, 1)
        self._ended = False  # the live system reached a terminal state (it stays there)
        self.command = 0.0
        # 100 (20 s at 5 Hz), not 10: while RPC batches flood the recorder a lost sample is
        # repaired only after a heartbeat; a keep-last 10 writer had replaced it by then
        self.js_pub = self.publish_on(JOINT_STATES)
        self.subscribe(COMMANDS, self._on_command)
        self.live_timer = self.create_timer(self.system.dt, self._live_step) if o.live else None
        self.get_logger().info(
            f"{role} task {kind}: d={self.system.state_dim}, A={self.system.actions.tolist()}, "
            f"dt={self.system.dt:g} s; publishing {n} transitions in batches of {bs} "
            f"on {self.trans_pub.topic_name}; model RPC on {self.model.request_topic}"
        )

    def description(self) -> dict:
        d = self.system.describe()
        d.update(
            role=self.role,
            subspace=list(self.space.subspace),
            features=self.task.features,
            seed=self.config.seed,
            samples=self.config.samples,
            transitions=int(self.options.n_transitions or self.config.samples),
            transition_layout="rows [s (d), a (1), s' (d)]",
        )
        return d

    # -- transitions ------------------------------------------------------------------
    def _publish_batch(self):
        if self._next_row >= self.transitions.shape[0]:
            self.trans_timer.cancel()
            if self._published:  # with autostart false nothing was sent yet
                self.get_logger().info(f"published all {self.transitions.shape[0]} transitions")
            return
        self._published = True
        rows = self.transitions[self._next_row : self._next_row + self.options.batch_size]
        self.trans_pub.publish(
            wire.encode_transitions(rows, self._next_row, self.transitions.shape[0])
        )
        self._next_row += rows.shape[0]

    def _on_params_set(self, params):
        # rclpy and the dataclass validated these already; only apply what can change
        for p in params:
            if p.name == "publish_rate":
                self.options = dataclasses.replace(self.options, publish_rate=p.value)
                self.trans_timer.timer_period_ns = int(1e9 / p.value)
                self.get_logger().info(f"publish_rate set to {p.value} Hz")
            elif p.name == "reset_seed":
                self.reset_seed = p.value

    def _republish(self, _req, resp):
        if not self.options.publish_transitions:
            resp.success, resp.message = False, "publish_transitions is false for this simulator"
            return resp
        again = " again" if self._published else ""
        self._next_row = 0
        self.trans_timer.reset()
        resp.success, resp.message = (
            True,
            f"publishing {self.transitions.shape[0]} transitions{again}",
        )
        return resp

    # -- model RPC --------------------------------------------------------------------
    def _model(self, batch):
        # actions only in A: the live system (commands) accepts only A; a model answering
        # other forces would let a caller learn dynamics no controller can use
        s, a = wire.decode_model_request(
            batch, {"state_names": self.system.state_names, "actions": self.system.actions}
        )
        successors = self.system.step(s, a)
        return wire.encode_model_reply(successors, self.system.transition_reward(s, a, successors))

    def _rollout(self, batch, tags):
        # the greedy policy of the request's Psi, rolled out by the core exactly as the
        # caller's library would (policies.rollout); only the noise-free model: a noisy
        # roll-out draws from the caller's noise stream, so the caller steps it itself
        if self.system.noisy:
            raise ValueError(
                "rollout: this task has process noise; its roll-outs are stepped through "
                "model/request with the caller's noise stream"
            )
        starts, steps, kind, psi, gamma, reply = wire.decode_rollout_request(
            batch, tags, self.system.state_dim
        )
        if reply == "samples" and not paper_form(self.system):
            raise ValueError(
                "rollout: reply 'samples' is Algorithm 4's re-sampling on a task of the "
                "paper's form (R(s), no terminal states); ask for 'states'"
            )
        phi = self._features.get(kind)
        if phi is None:
            phi = self._features[kind] = Features.for_system(kind, self.system)
        policy = GreedyPolicy(self.system, phi, psi, gamma)  # checks len(psi), gamma
        if reply == "rewards":
            return wire.encode_rollout_rewards(
                *rollout_rewards(self.system, policy, starts, steps)
            )
        if reply == "samples":
            return wire.encode_rollout_samples(*greedy_rollout_successors(policy, starts, steps))
        return wire.encode_rollout_reply(*rollout(self.system, policy, starts, steps))

    # -- live system (ros2_control conventions) ------------------------------------------
    def _on_command(self, msg):
        self.command = wire.decode_command(msg, self.system.actions)

    def _live_step(self):
        if self._ended:
            return  # a terminal state is absorbing: ~/reset starts a new episode
        self.state = self.system.sample_step(self.state, self.command, self.live_rng)
        if self.system.episodic and self.system.terminal(self.state)[0]:
            self._ended = True
            self.get_logger().info(
                "the live system reached a terminal state; it stays there until ~/reset"
            )
        self._publish_state()

    def _publish_state(self):
        # effort: the command the step into this state applied (0 after a reset)
        view = joint_view(self.system, self.state[0], self.command)
        self.js_pub.publish(joint_state_msg(*view, self.get_clock().now().to_msg()))

    def _reset(self, _req, resp):
        # reset_seed >= 0: every reset starts from the one state that seed draws (a
        # controller's legs compare policies from the same start); -1: the live generator's
        # next draw
        self.state = reset_start(
            self.system, self.live_rng if self.reset_seed < 0 else self.reset_seed
        )
        self.command = 0.0
        self._ended = False
        if self.live_timer is not None:
            # the start state goes out now and the next step comes a full period later:
            # a controller has that period to answer it (its first command is then applied)
            self.live_timer.reset()
            self._publish_state()
        resp.success, resp.message = (
            True,
            f"state reset to {np.asarray(self.state, dtype=float).ravel().tolist()}",
        )
        return resp

    def destroy_node(self) -> None:
        self.model.destroy()
        self.rollouts.destroy()
        return super().destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(SimulatorNode, argv)


if __name__ == "__main__":
    sys.exit(main())
