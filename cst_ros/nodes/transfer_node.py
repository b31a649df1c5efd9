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

import sys
import threading
import time
from collections.abc import Sequence

import numpy as np

from cst_ros.core.experiment import learn_pi_tr
from cst_ros.core.features import Features
from cst_ros.core.policies import GreedyPolicy
from cst_ros.nodes.common import (
    RemoteSystem,
    declare_allowed_kinds,
    declare_experiment,
    make_setup,
)
from cst_ros.nodes.options import TransferOptions
from cst_ros.ros import messages as wire
from cst_ros.ros.messages import (
    CHI,
    MODEL,
    PI_TR,
    PI_TR_DIAGNOSTICS,
    PI_TR_RPC,
    PSI,
    REBUILD,
    TASK_DESCRIPTION,
    parse_description,
    same_task,
    space_matches,
)
from cst_ros.ros.node import CstNode
from cst_ros.ros.params import declare_section
from cst_ros.ros.rpc import client, serve
from cst_ros.ros.runner import run_node

ROLES = ("source", "target")


def consistency_problem(inputs: dict) -> str | None:
    """Why the set of inputs cannot belong together, or None.

    Checked whenever an input arrives, so a message that contradicts the accepted ones
    is refused and the last good set stays.
    """
    chi, psi = inputs["chi"], inputs["psi"]
    for role, space_attr in (("source", "source_space"), ("target", "target_space")):
        desc = inputs[role]
        if (
            desc is not None
            and chi is not None
            and not space_matches(getattr(chi, space_attr), desc)
        ):
            return f"chi's {role} space does not match the {role} task description"
    source = inputs["source"]
    if source is not None and psi is not None:
        features, weights = psi
        want = Features(features, source["state_names"], source["angle_names"]).n_features
        if weights.size != want:
            return (
                f"Psi has {weights.size} weights, the source task's {features} features are {want}"
            )
    return None


class TransferNode(CstNode):
    OPTIONS = (TransferOptions,)  # its own parameters, for --help (cst_ros.ros.usage)

    def __init__(self):
        super().__init__("transfer")
        # source.gamma: pi1*'s own discount, for its greedy actions
        self.config, self.run_id = declare_experiment(
            self, ("transfer", "mapping"), {"source": ("gamma",)}
        )
        self.allowed_kinds = declare_allowed_kinds(self)
        self.options = declare_section(self, TransferOptions)
        self.lock = threading.Lock()
        self.inputs = {"source": None, "target": None, "chi": None, "psi": None}
        self.pi_tr = None
        # one executor thread (run_node): a build delays queries instead of racing them
        for r in ROLES:
            topic = f"{r}/{TASK_DESCRIPTION.name}"
            self.subscribe(TASK_DESCRIPTION, lambda m, r=r: self._on_desc(r, m), topic)
        self.subscribe(CHI, self._on_chi)
        self.subscribe(PSI, self._on_psi, self.options.source_psi_topic)
        self.models = {
            r: client(MODEL, self, prefix=f"{r}/{MODEL.name}", retry_busy=True) for r in ROLES
        }
        self.pi_pub = self.publish_on(PI_TR)
        self.diagnostics = self.diagnostics_on(PI_TR_DIAGNOSTICS, "cst_ros/transfer/pi_tr")
        self.server = serve(self, PI_TR_RPC, self._query)
        self.trigger(REBUILD, self._rebuild_srv)
        self.get_logger().info(
            "waiting for chi, pi1* (Psi on "
            f"{self.options.source_psi_topic}) and both task descriptions"
        )

    # -- inputs -----------------------------------------------------------------------
    def _on_desc(self, role, msg):
        desc = parse_description(msg.data, role, self.allowed_kinds)
        old = self.inputs[role]
        if old is not None:
            if same_task(old, desc):
                return  # the latched description again: nothing to rebuild
            raise ValueError(
                f"differs from the {role} task already in use ({old['kind']}); "
                f"restart the transfer node to change tasks"
            )
        self._set_input(role, desc)

    def _on_chi(self, msg):
        self._set_input("chi", wire.decode_chi(msg, self.config.mapping.beta1))

    def _on_psi(self, msg):
        self._set_input("psi", wire.decode_psi(msg))

    def _set_input(self, key, value):
        with self.lock:
            candidate = dict(self.inputs, **{key: value})
            problem = consistency_problem(candidate)
            if problem:
                raise ValueError(f"new {key} refused, the accepted inputs are kept: {problem}")
            self.inputs = candidate
            ready = all(v is not None for v in self.inputs.values())
        if ready:
            try:
                self._build()
            except Exception as exc:  # noqa: BLE001 - e.g. beta2 keeps nothing, a model RPC timed out
                line = (
                    f"building pi_tr failed (new {key} accepted): {exc}; call ~/rebuild to retry"
                )
                self.get_logger().error(line)
                # latched, as the mapper's: the build failed on a complete set of inputs; a
                # new input or ~/rebuild tries again, and a success replaces this status
                self.diagnostics.publish(line, {"error": str(exc)}, error=True)

    # -- Algorithm 3 ----------------------------------------------------------------------
    def _build(self):
        with self.lock:
            inputs = dict(self.inputs)
        missing = [k for k, v in inputs.items() if v is None]
        if missing:
            raise ValueError(f"cannot build pi_tr yet: waiting for {missing}")
        source = RemoteSystem(inputs["source"], self.models["source"], allow=self.allowed_kinds)
        target = RemoteSystem(inputs["target"], self.models["target"], allow=self.allowed_kinds)
        features, psi = inputs["psi"]
        setup = make_setup(self.config, source=source, target=target)
        pi1 = GreedyPolicy(
            source, Features.for_system(features, source), psi, setup.gamma("source")
        )
        c = self.config
        self.get_logger().info(
            f"building pi_tr from m={c.samples} target states "
            f"(seed {c.seed}, beta2={c.transfer.beta2:g})"
        )
        t0 = time.perf_counter()
        pi_tr = learn_pi_tr(setup, inputs["chi"], pi1, c.samples, c.seed)
        fit_seconds = time.perf_counter() - t0
        if self.options.query_threads:
            pi_tr.set_n_jobs(self.options.query_threads)
        self.pi_tr = pi_tr
        self.pi_pub.publish(wire.encode_pi_tr(pi_tr))
        diag = {
            "m": int(pi_tr.distances_.size),
            "accepted": int(pi_tr.states_.shape[0]),
            "accepted_fraction": pi_tr.accepted_fraction_,
            "beta2": pi_tr.beta2,
            "distance_median": float(np.median(pi_tr.distances_)),
            "fit_seconds": fit_seconds,
        }
        self.diagnostics.publish("pi_tr built", diag)
        self.get_logger().info(
            f"pi_tr ready: kept {diag['accepted']}/{diag['m']} "
            f"({diag['accepted_fraction']:.3f}) within beta2; answering on "
            f"{self.server.request_topic}"
        )
        return diag

    def _rebuild_srv(self, _req, resp):
        return self.trigger_reply("rebuild", self._build, resp)

    def _query(self, states):
        pi_tr = self.pi_tr
        if pi_tr is None:
            missing = [k for k, v in self.inputs.items() if v is None]
            raise ValueError(
                "pi_tr is not built yet: "
                + (f"waiting for {missing}" if missing else "the last build failed (see the log)")
            )
        return pi_tr.predict(states)[:, None]

    def destroy_node(self) -> None:
        self.server.destroy()
        for c in self.models.values():
            c.close()
        return super().destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    # run_node's single-threaded executor: a rebuild delays queries rather than racing them
    return run_node(TransferNode, argv)


if __name__ == "__main__":
    sys.exit(main())
