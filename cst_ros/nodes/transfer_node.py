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
import time
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from cst_ros.core.config import Section, setting
from cst_ros.core.experiment import learn_pi_tr
from cst_ros.core.features import FEATURE_SETS, Features
from cst_ros.core.inter_state_mapping import InterStateMapping
from cst_ros.core.policies import GreedyPolicy
from cst_ros.nodes.common import (
    CHI,
    MODEL_REPLY,
    MODEL_REQUEST,
    PI_TR,
    PI_TR_REPLY,
    PI_TR_REQUEST,
    TASK_DESCRIPTION,
    Diagnostics,
    RemoteSystem,
    declare_experiment,
    guarded,
    introspect,
    latched_qos,
    make_setup,
    parse_description,
    same_task,
    space_from_json,
    space_matches,
    tag_int,
    tag_value,
    trigger_reply,
)
from cst_ros.ros.arrays import MAX_ABS, MAX_ABS_PSI, MAX_COLS, batch_to_msg, msg_tags, msg_to_batch
from cst_ros.ros.params import declare_section
from cst_ros.ros.rpc import ArrayRpcClient, ArrayRpcServer
from cst_ros.ros.runner import run_node

ROLES = ("source", "target")


def _lwr_settings(text):
    d = json.loads(text) if isinstance(text, str) else None
    if not isinstance(d, dict) or set(d) != {"n_neighbors", "bandwidth", "ridge"}:
        raise ValueError(
            "chi message: tag lwr must be a JSON object with n_neighbors, bandwidth, ridge"
        )
    k, h, r = d["n_neighbors"], d["bandwidth"], d["ridge"]
    if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= 10_000:
        raise ValueError(
            f"chi message: lwr n_neighbors must be an integer in [1, 10000], got {k!r}"
        )
    for name, v, ok in (
        ("bandwidth", h, h is None or _positive(h)),
        ("ridge", r, _positive(r) or r == 0),
    ):
        if not ok:
            raise ValueError(f"chi message: lwr {name} must be a finite number > 0, got {v!r}")
    return d


def _positive(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v < float("inf")


def chi_from_msg(msg, beta1):
    """Rebuild chi (an InterStateMapping) from the mapper's latched message, validated."""
    tags = msg_tags(msg)
    spaces = [tag_value(tags, k) for k in ("source_space", "target_space")]
    lwr = tag_value(tags, "lwr")
    if None in spaces or lwr is None:
        raise ValueError(
            "chi message: expected tags x_dim, y_dim, lwr, source_space, target_space"
        )
    src, tgt = (
        space_from_json(s, f"chi message: tag {k}")
        for s, k in zip(spaces, ("source_space", "target_space"))
    )
    try:
        lwr = _lwr_settings(lwr)
    except (json.JSONDecodeError, RecursionError):
        raise ValueError("chi message: tag lwr is not JSON") from None
    # the embedding (angles as cos, sin) fixes both widths; the tags must agree
    x_want, y_want = (sp.dim + len(sp.angle_names) for sp in (tgt, src))
    x_dim = tag_int(tags, "x_dim", None, 1, MAX_COLS)
    y_dim = tag_int(tags, "y_dim", y_want, 1, MAX_COLS)
    if (x_dim, y_dim) != (x_want, y_want):
        raise ValueError(
            f"chi message: x_dim/y_dim {x_dim}/{y_dim} do not match the spaces' "
            f"embedded widths {x_want}/{y_want}"
        )
    rows = msg_to_batch(msg, dim=x_dim + y_dim, max_abs=MAX_ABS)
    chi = InterStateMapping(
        src,
        tgt,
        beta1=beta1,
        n_neighbors=lwr["n_neighbors"],
        bandwidth=lwr["bandwidth"],
        ridge=lwr["ridge"],
    )
    return chi.set_training_set(rows[:, :x_dim], rows[:, x_dim:])


def consistency_problem(inputs):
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


@dataclass(frozen=True)
class TransferOptions(Section):
    """The transfer node's own parameters (the experiment's are in ``self.config``)."""

    source_psi_topic: str = setting("source/fvi/psi", "where pi1*'s Psi is published")
    query_threads: int = setting(
        -1, "KD-tree threads per action query (-1: all cores, 0 or 1: one)", range=(-1, 256)
    )


class TransferNode(Node):
    def __init__(self):
        super().__init__("transfer")
        self.config, self.run_id = declare_experiment(self, ("transfer", "mapping"))
        self.options = declare_section(self, TransferOptions)
        self.lock = threading.Lock()
        self.inputs = {"source": None, "target": None, "chi": None, "psi": None}
        self.pi_tr = None
        # one executor thread (run_node): a build delays queries instead of racing them
        for r in ROLES:
            self.create_subscription(
                String,
                f"{r}/{TASK_DESCRIPTION}",
                guarded(self, f"{r}/{TASK_DESCRIPTION}", lambda m, r=r: self._on_desc(r, m)),
                latched_qos(),
            )
        self.create_subscription(
            Float64MultiArray, CHI, guarded(self, CHI, self._on_chi), latched_qos()
        )
        psi_topic = self.options.source_psi_topic
        self.create_subscription(
            Float64MultiArray, psi_topic, guarded(self, psi_topic, self._on_psi), latched_qos()
        )
        self.models = {
            r: ArrayRpcClient(f"{r}/{MODEL_REQUEST}", f"{r}/{MODEL_REPLY}", node=self)
            for r in ROLES
        }
        self.pi_pub = self.create_publisher(Float64MultiArray, PI_TR, latched_qos())
        self.diagnostics = Diagnostics(self, "pi_tr/diagnostics", "cst_ros/transfer/pi_tr")
        self.server = ArrayRpcServer(self, PI_TR_REQUEST, PI_TR_REPLY, self._query)
        introspect(self, self.create_service(Trigger, "~/rebuild", self._rebuild_srv))
        self.get_logger().info(
            "waiting for chi, pi1* (Psi on "
            f"{self.options.source_psi_topic}) and both task descriptions"
        )

    # -- inputs -----------------------------------------------------------------------
    def _on_desc(self, role, msg):
        desc = parse_description(msg.data, role)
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
        self._set_input("chi", chi_from_msg(msg, self.config.mapping.beta1))

    def _on_psi(self, msg):
        features = tag_value(msg_tags(msg), "features")
        if features not in FEATURE_SETS:
            raise ValueError(f"expected a 'features:<kind>' tag with kind in {list(FEATURE_SETS)}")
        psi = msg_to_batch(msg, rows=1, max_abs=MAX_ABS_PSI)[0].copy()
        self._set_input("psi", (features, psi))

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
                self.get_logger().error(
                    f"building pi_tr failed (new {key} accepted): {exc}; call ~/rebuild to retry"
                )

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
        setup = make_setup(self.config, source=source, target=target)
        c = self.config
        self.get_logger().info(
            f"building pi_tr from m={c.samples} target states "
            f"(seed {c.seed}, beta2={c.transfer.beta2:g})"
        )
        t0 = time.perf_counter()
        pi_tr = learn_pi_tr(setup, inputs["chi"], pi1, c.samples, c.seed)
        fit_seconds = time.perf_counter() - t0
        if self.options.query_threads:
            pi_tr.lwr_.n_jobs = self.options.query_threads
        self.pi_tr = pi_tr
        rows = np.concatenate([pi_tr.states_, pi_tr.actions_[:, None]], axis=1)
        self.pi_pub.publish(
            batch_to_msg(
                rows,
                tags=[
                    "action_set:" + json.dumps(pi_tr.action_set_.tolist()),
                    f"accepted_fraction:{pi_tr.accepted_fraction_:.6f}",
                ],
            )
        )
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
        return trigger_reply(self, "rebuild", self._build, resp)

    def _query(self, states):
        pi_tr = self.pi_tr
        if pi_tr is None:
            missing = [k for k, v in self.inputs.items() if v is None]
            raise ValueError(
                "pi_tr is not built yet: "
                + (f"waiting for {missing}" if missing else "the last build failed (see the log)")
            )
        return pi_tr.predict(states)[:, None]

    def destroy_node(self):
        self.server.destroy()
        for c in self.models.values():
            c.close()
        return super().destroy_node()


def main(argv=None):
    # run_node's single-threaded executor: a rebuild delays queries rather than racing them
    return run_node(TransferNode, argv)


if __name__ == "__main__":
    sys.exit(main())
