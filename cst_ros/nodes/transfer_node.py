"""transfer_node: builds the transferred policy pi_tr (Algorithm 3) and answers action queries.

Subscribes:
  chi                                     Float64MultiArray, latched (mapper_node)
  source/fvi/psi                          Float64MultiArray, latched: pi1*'s Psi (fvi_node)
  source/task_description, target/task_description
Uses the simulators' model RPCs (source/model/*, target/model/*) for P1 and P2.
Publishes:
  pi_tr              Float64MultiArray, latched: the collected pairs, rows [s2 (d2), a2 (1)]
  pi_tr/diagnostics  diagnostic_msgs/DiagnosticArray, latched (also on /diagnostics)
Serves:
  pi_tr/request -> pi_tr/reply   target states (n, d2) -> actions (n, 1) in A2
  ~/rebuild                      std_srvs/Trigger: build pi_tr again from the latest inputs
"""
import json
import sys
import threading

import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from cst_ros.core.experiment import learn_pi_tr
from cst_ros.core.features import Features
from cst_ros.core.inter_state_mapping import InterStateMapping, StateSpace
from cst_ros.core.policies import GreedyPolicy
from cst_ros.nodes.common import (CHI, EXPERIMENT_PARAMS, MODEL_REPLY, MODEL_REQUEST, PI_TR,
                                  PI_TR_REPLY, PI_TR_REQUEST, TASK_DESCRIPTION, TRANSFER_PARAMS,
                                  MAPPING_PARAMS, Diagnostics, RemoteSystem, introspect,
                                  latched_qos, make_setup, parse_description, tag_value,
                                  trigger_reply)
from cst_ros.ros.arrays import batch_to_msg, msg_tags, msg_to_batch
from cst_ros.ros.params import Param, declare_params
from cst_ros.ros.rpc import ArrayRpcClient, ArrayRpcServer
from cst_ros.ros.runner import run_node

ROLES = ("source", "target")


def chi_from_msg(msg, values):
    """Rebuild chi (an InterStateMapping) from the mapper's latched message."""
    tags = msg_tags(msg)
    x_dim = int(tag_value(tags, "x_dim", "0"))
    spaces = [tag_value(tags, k) for k in ("source_space", "target_space")]
    lwr = tag_value(tags, "lwr")
    if not x_dim or None in spaces or lwr is None:
        raise ValueError("chi message: expected tags x_dim, lwr, source_space, target_space")
    rows = msg_to_batch(msg)
    src, tgt = (StateSpace(**json.loads(s)) for s in spaces)
    lwr = json.loads(lwr)
    chi = InterStateMapping(src, tgt, beta1=values["mapping.beta1"],
                            n_neighbors=lwr["n_neighbors"], bandwidth=lwr["bandwidth"],
                            ridge=lwr["ridge"])
    return chi.set_training_set(rows[:, :x_dim], rows[:, x_dim:])


class TransferNode(Node):
    def __init__(self):
        super().__init__("transfer")
        self.values = declare_params(self, EXPERIMENT_PARAMS + TRANSFER_PARAMS + MAPPING_PARAMS + [
            Param("source_psi_topic", "source/fvi/psi", "where pi1*'s Psi is published",
                  read_only=True),
            Param("query_threads", -1, "KD-tree threads per action query (-1: all cores, 0 or 1: one)",
                  range=(-1, 256), read_only=True),
        ])
        self.lock = threading.Lock()
        self.inputs = {"source": None, "target": None, "chi": None, "psi": None}
        self.pi_tr = None
        # one executor thread (run_node): a build delays queries instead of racing them
        for r in ROLES:
            self.create_subscription(String, f"{r}/{TASK_DESCRIPTION}",
                                     lambda m, r=r: self._on_desc(r, m), latched_qos())
        self.create_subscription(Float64MultiArray, CHI, self._on_chi, latched_qos())
        self.create_subscription(Float64MultiArray, self.values["source_psi_topic"],
                                 self._on_psi, latched_qos())
        self.models = {r: ArrayRpcClient(f"{r}/{MODEL_REQUEST}", f"{r}/{MODEL_REPLY}", node=self)
                       for r in ROLES}
        self.pi_pub = self.create_publisher(Float64MultiArray, PI_TR, latched_qos())
        self.diagnostics = Diagnostics(self, "pi_tr/diagnostics", "cst_ros/transfer/pi_tr")
        self.server = ArrayRpcServer(self, PI_TR_REQUEST, PI_TR_REPLY, self._query)
        introspect(self, self.create_service(Trigger, "~/rebuild", self._rebuild_srv))
        self.get_logger().info("waiting for chi, pi1* (Psi on "
                               f"{self.values['source_psi_topic']}) and both task descriptions")

    # -- inputs -----------------------------------------------------------------------
    def _on_desc(self, role, msg):
        try:
            self._set_input(role, parse_description(msg.data))
        except ValueError as exc:
            self.get_logger().error(f"{role}/{TASK_DESCRIPTION}: {exc}")

    def _on_chi(self, msg):
        try:
            self._set_input("chi", chi_from_msg(msg, self.values))
        except ValueError as exc:
            self.get_logger().error(f"{CHI}: rejected: {exc}")

    def _on_psi(self, msg):
        try:
            psi = msg_to_batch(msg, rows=1)[0].copy()
            features = tag_value(msg_tags(msg), "features")
            if features is None:
                raise ValueError("expected a 'features:<kind>' tag")
            self._set_input("psi", (features, psi))
        except ValueError as exc:
            self.get_logger().error(f"{self.values['source_psi_topic']}: rejected: {exc}")

    def _set_input(self, key, value):
        with self.lock:
            self.inputs[key] = value
            ready = all(v is not None for v in self.inputs.values())
        if ready:
            try:
                self._build()
            except Exception as exc:  # noqa: BLE001 - e.g. beta2 keeps nothing, a model RPC timed out
                self.get_logger().error(f"building pi_tr failed (new {key} accepted): {exc}; "
                                        f"call ~/rebuild to retry")

    # -- Algorithm 3 ----------------------------------------------------------------------
    def _build(self):
        with self.lock:
            inputs = dict(self.inputs)
        missing = [k for k, v in inputs.items() if v is None]
        if missing:
            raise ValueError(f"cannot build pi_tr yet: waiting for {missing}")
        source = RemoteSystem(inputs["source"], self.models["source"])
        target = RemoteSystem(inputs["target"], self.models["target"])
        features, psi = inputs["psi"]
        pi1 = GreedyPolicy(source, Features.for_system(features, source), psi)
        setup = make_setup(self.values, source=source, target=target)
        self.get_logger().info(f"building pi_tr from m={self.values['samples']} target states "
                               f"(seed {self.values['seed']}, beta2={self.values['transfer.beta2']:g})")
        pi_tr = learn_pi_tr(setup, inputs["chi"], pi1, self.values["samples"], self.values["seed"])
        if self.values["query_threads"]:
            pi_tr.lwr_.n_jobs = self.values["query_threads"]
        self.pi_tr = pi_tr
        rows = np.concatenate([pi_tr.states_, pi_tr.actions_[:, None]], axis=1)
        self.pi_pub.publish(batch_to_msg(rows, tags=[
            "action_set:" + json.dumps(pi_tr.action_set_.tolist()),
            f"accepted_fraction:{pi_tr.accepted_fraction_:.6f}"]))
        diag = {"m": int(pi_tr.distances_.size), "accepted": int(pi_tr.states_.shape[0]),
                "accepted_fraction": pi_tr.accepted_fraction_, "beta2": pi_tr.beta2,
                "distance_median": float(np.median(pi_tr.distances_))}
        self.diagnostics.publish("pi_tr built", diag)
        self.get_logger().info(f"pi_tr ready: kept {diag['accepted']}/{diag['m']} "
                               f"({diag['accepted_fraction']:.3f}) within beta2; answering on "
                               f"{self.server.request_topic}")
        return diag

    def _rebuild_srv(self, _req, resp):
        return trigger_reply(self, "rebuild", self._build, resp)

    def _query(self, states):
        pi_tr = self.pi_tr
        if pi_tr is None:
            missing = [k for k, v in self.inputs.items() if v is None]
            raise ValueError("pi_tr is not built yet: " + (
                f"waiting for {missing}" if missing else "the last build failed (see the log)"))
        return pi_tr.predict(states)[:, None]

    def destroy_node(self):
        for c in self.models.values():
            c.close()
        return super().destroy_node()


def main(argv=None):
    # run_node's single-threaded executor: a rebuild delays queries rather than racing them
    return run_node(TransferNode, argv)


if __name__ == "__main__":
    sys.exit(main())
