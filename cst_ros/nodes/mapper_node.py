"""mapper_node: learns the inter-state mapping chi (Algorithm 2) from both tasks' transitions.

Subscribes:
  source/task_description, target/task_description   std_msgs/String (latched JSON)
  source/transitions, target/transitions             std_msgs/Float64MultiArray
Publishes:
  chi              std_msgs/Float64MultiArray, latched: chi's training set, rows
                   [x (embedded s2), y (embedded s1)], tags give the split and spaces
  chi/diagnostics  diagnostic_msgs/DiagnosticArray, latched (also on /diagnostics)
Serves:
  chi/request -> chi/reply   target states (n, d2) -> chi(s2) (n, d1)
  ~/learn                    std_srvs/Trigger: learn now from what has arrived
chi is learned automatically once n1 and n2 transitions have arrived.
"""

import sys
import threading
import time
from collections.abc import Sequence

from cst_ros.core import experiment
from cst_ros.core.state_space import StateSpace
from cst_ros.nodes.common import (
    TransitionBuffer,
    declare_allowed_kinds,
    declare_experiment,
    make_setup,
)
from cst_ros.nodes.options import MapperOptions
from cst_ros.ros import messages as wire
from cst_ros.ros.messages import (
    CHI,
    CHI_DIAGNOSTICS,
    CHI_RPC,
    LEARN,
    TASK_DESCRIPTION,
    TRANSITIONS,
    parse_description,
    same_task,
)
from cst_ros.ros.node import CstNode
from cst_ros.ros.params import declare_section
from cst_ros.ros.rpc import serve
from cst_ros.ros.runner import run_node

ROLES = ("source", "target")


def space_of(desc: dict) -> StateSpace:
    return StateSpace(desc["state_names"], desc["angle_names"], desc["subspace"])


class MapperNode(CstNode):
    OPTIONS = (MapperOptions,)  # its own parameters, for --help (cst_ros.ros.usage)

    def __init__(self):
        super().__init__("mapper")
        self.config, self.run_id = declare_experiment(self, ("mapping",))
        self.allowed_kinds = declare_allowed_kinds(self)
        self.options = declare_section(self, MapperOptions)
        self.need = {
            "source": self.options.n_source or self.config.samples,
            "target": self.options.n_target or self.config.samples,
        }
        self.lock = threading.Lock()
        self.desc = {r: None for r in ROLES}
        self.buffers = {r: TransitionBuffer(r, self.need[r]) for r in ROLES}
        self.chi = None
        self.last_error = None
        for r in ROLES:
            desc_topic, trans_topic = f"{r}/{TASK_DESCRIPTION.name}", f"{r}/{TRANSITIONS.name}"
            self.subscribe(TASK_DESCRIPTION, lambda m, r=r: self._on_desc(r, m), desc_topic)
            self.subscribe(TRANSITIONS, lambda m, r=r: self._on_transitions(r, m), trans_topic)
        self.chi_pub = self.publish_on(CHI)
        self.diagnostics = self.diagnostics_on(CHI_DIAGNOSTICS, "cst_ros/mapper/chi")
        self.server = serve(self, CHI_RPC, self._query)
        self.trigger(LEARN, self._learn_srv)
        self.get_logger().info(
            f"waiting for {self.need['source']} source and "
            f"{self.need['target']} target transitions"
        )

    def _on_desc(self, role, msg):
        desc = parse_description(msg.data, role, self.allowed_kinds)
        with self.lock:
            old = self.desc[role]
            if old is not None:
                if same_task(old, desc):
                    return  # the latched description again (e.g. a restarted simulator)
                # the collected transitions belong to the first task: keep it
                raise ValueError(
                    f"differs from the {role} task already in use "
                    f"({old['kind']}); restart the mapper to change tasks"
                )
            self.desc[role] = desc
            early = self.buffers[role].take_early()
        for m in early:  # batches that overtook the description on another topic
            self.guarded(
                f"{role}/{TRANSITIONS.name}", lambda m, r=role: self._on_transitions(r, m)
            )(m)

    def _on_transitions(self, role, msg):
        with self.lock:
            d = self.desc[role]
            if d is None:
                self.buffers[role].hold_early(msg)
                return
        rows, first = wire.decode_transitions(msg, d)
        with self.lock:
            self.buffers[role].add(rows, first)
            ready = all(b.full for b in self.buffers.values()) and self.chi is None
        if ready:
            try:
                self._learn()
            except Exception as exc:  # noqa: BLE001 - e.g. beta1 matches nothing: log, keep serving
                self.last_error = str(exc)
                line = f"learning chi failed: {exc}; call ~/learn to retry"
                self.get_logger().error(line)
                # latched: whoever runs the graph sees that the stage failed on its complete
                # inputs (a launch ends with the line); ~/learn stays, and a success there
                # replaces this status
                self.diagnostics.publish(line, {"error": str(exc)}, error=True)

    def _learn(self):
        with self.lock:
            if any(self.desc[r] is None or not self.buffers[r].batches for r in ROLES):
                raise ValueError(
                    "no transitions of both tasks yet: "
                    + ", ".join(b.progress() for b in self.buffers.values())
                )
            data = {r: self.buffers[r].rows() for r in ROLES}
            desc = dict(self.desc)
        setup = make_setup(
            self.config,
            source_space=space_of(desc["source"]),
            target_space=space_of(desc["target"]),
        )
        d1, d2 = (len(desc[r]["state_names"]) for r in ROLES)
        src, tgt = data["source"], data["target"]
        t0 = time.perf_counter()
        chi = experiment.fit_chi(
            setup,
            src[:, :d1],
            src[:, d1 + 1 :],
            tgt[:, :d2],
            tgt[:, d2 + 1 :],
            self.config.seed,
            source=desc["source"],
            target=desc["target"],
        )
        fit_seconds = time.perf_counter() - t0
        self.chi = chi
        # chi's own spaces: with mapping.subspace auto they carry the subspace it found
        self.chi_pub.publish(wire.encode_chi(chi, chi.source_space, chi.target_space))
        if chi.subspace_search_:
            found = chi.subspace_search_
            self.get_logger().info(
                f"common subspace found: {found['subspace']['source']} <-> "
                f"{found['subspace']['target']} (score {found['score']:.3f} nats, margin "
                f"{found['margin'] if found['margin'] is None else round(found['margin'], 3)} "
                f"over {found['n_candidates'] - 1} other candidates, {found['seconds']:.2f} s)"
            )
        diag = {**chi.diagnostics(), "fit_seconds": fit_seconds}
        self.diagnostics.publish(f"chi learned from n1={src.shape[0]}, n2={tgt.shape[0]}", diag)
        self.get_logger().info(
            f"chi learned: n1={src.shape[0]}, n2={tgt.shape[0]}, matched "
            f"{diag['matched_fraction']:.3f} within beta1={diag['beta1']:g} (median distance "
            f"{diag['distance_median']:.3g}), {diag['n_pairs']} training pairs"
        )
        return diag

    def _learn_srv(self, _req, resp):
        return self.trigger_reply("learn", self._learn, resp)

    def _query(self, states):
        chi = self.chi
        if chi is None:
            if self.last_error:
                raise ValueError(f"chi is not learned: the last attempt failed: {self.last_error}")
            raise ValueError(
                "chi is not learned yet: waiting for transitions ("
                + ", ".join(b.progress() for b in self.buffers.values())
                + ")"
            )
        return chi.predict(states)

    def destroy_node(self) -> None:
        self.server.destroy()
        return super().destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(MapperNode, argv)


if __name__ == "__main__":
    sys.exit(main())
