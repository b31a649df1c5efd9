"""fvi_node: fitted value iteration for one task (Algorithms 1 and 4).

mode=source       pi1*: Algorithm 4 from a random prior on the source task
mode=transfer     Algorithm 4 on the target task from pi_tr's samples (queried from
                  transfer_node), plus Algorithm 1 on those samples; with guard.enabled
                  the negative-transfer guard first rolls pi_tr and a random policy out
                  on the model and falls back to the random prior if pi_tr is no better
mode=no_transfer  the same from a uniformly random prior (the baseline)
mode=uniform      the same from n states uniform in the box (Algorithm 1, line 1)
Run it in the task's namespace (/source or /target): it uses that simulator's
task_description and model RPC.  With model:=learned (target modes) Algorithms 1 and 4
plan on a dynamics model learned from the task's `samples` transitions (~transitions, as
the simulator or a bag replay publishes them); the policies are still evaluated on the
simulator's model.
Publishes:
  ~/psi       Float64MultiArray, latched: Psi (1 x p), tags features:<kind>, mode:<mode>
  ~/progress  std_msgs/String: JSON per outer iteration {outer, backups, delta, seconds}
  ~/result    std_msgs/String, latched: JSON with the evaluation, iterations and seconds
Serves:
  ~/run       std_srvs/Trigger: start (again), or as soon as the inputs are there;
              with autostart (default) the run starts by itself when they are
"""

import sys
import threading
import time
from collections.abc import Sequence

import numpy as np

from cst_ros.core import experiment
from cst_ros.nodes.common import (
    RemotePolicy,
    RemoteSystem,
    TransitionBuffer,
    declare_allowed_kinds,
    declare_experiment,
    make_setup,
)
from cst_ros.nodes.options import FviOptions
from cst_ros.ros import messages as wire
from cst_ros.ros.messages import (
    MODEL,
    PI_TR,
    PI_TR_RPC,
    PROGRESS,
    PSI,
    RESULT,
    ROLLOUT,
    RUN,
    TASK_DESCRIPTION,
    TRANSITIONS,
    parse_description,
    same_task,
)
from cst_ros.ros.node import CstNode
from cst_ros.ros.params import declare_section
from cst_ros.ros.rpc import client
from cst_ros.ros.runner import run_node


class FviNode(CstNode):
    OPTIONS = (FviOptions,)  # its own parameters, for --help (cst_ros.ros.usage)

    def __init__(self):
        super().__init__("fvi")
        self.options = declare_section(self, FviOptions)
        self.mode = self.options.mode
        self.role = "source" if self.mode == "source" else "target"
        # pi1*'s own Algorithm 4 options are source.* whatever the mode (as before)
        tasks = {"source": ("fvi_samples", "sample_handling", "stop", "gamma")}
        tasks[self.role] = tasks.get(self.role, ()) + ("subspace", "features")
        sections = ("fvi", "evaluation") + (("guard",) if self.mode == "transfer" else ())
        self.config, self.run_id = declare_experiment(self, sections, tasks)
        self.allowed_kinds = declare_allowed_kinds(self)
        self.desc = None
        self.pi_tr_ready = False
        self.thread = None
        self.armed = False  # ~/run was called before the inputs arrived
        self.lock = threading.Lock()
        self.subscribe(TASK_DESCRIPTION, self._on_desc)
        # the graph's own clients wait out another client's flood ('busy'), see rpc.py
        self.model = client(MODEL, self, retry_busy=True)
        # a whole greedy roll-out per request: retried after 10 s, not 2, since a long one
        # is still being computed (a retry would compute it again)
        self.rollouts = client(ROLLOUT, self, retry=10.0, retry_busy=True)
        self.buffer = None  # model learned: the task's transitions
        if self.options.model == "learned":
            if self.mode == "source":
                raise ValueError("parameter 'model': learned is for the target modes only")
            self.buffer = TransitionBuffer(self.role, self.config.samples)
            self.subscribe(TRANSITIONS, self._on_transitions)
        self.policy_client = None
        if self.mode == "transfer":
            prefix = self.options.pi_tr_prefix
            self.subscribe(PI_TR, self._on_pi_tr, prefix)
            self.policy_client = client(PI_TR_RPC, self, prefix=prefix, retry_busy=True)
        self.psi_pub = self.publish_on(PSI)
        # progress is latched(100): a writer can match the recorder's reader later than the
        # launch's start gate sees that reader (measured: 12 of 17 progress messages missing
        # in 1 of 20 soak runs, no loss event); its history then still reaches the recorder
        self.progress_pub = self.publish_on(PROGRESS)
        self.result_pub = self.publish_on(RESULT)
        self.trigger(RUN, self._run_srv)
        waiting = "task description" + (" and pi_tr" if self.mode == "transfer" else "")
        if self.buffer is not None:
            waiting += f" and {self.config.samples} transitions (model learned)"
        self.get_logger().info(f"mode {self.mode}: waiting for the {waiting}")

    def _on_desc(self, msg):
        desc = parse_description(msg.data, self.role, self.allowed_kinds)
        for key in ("subspace", "features"):
            mine = getattr(getattr(self.config, self.role), key)
            mine = list(mine) if isinstance(mine, tuple) else mine
            if desc[key] != mine:
                raise ValueError(
                    f"'{key}' is {desc[key]!r}, this node's {self.role}.{key} is {mine!r}"
                )
        if self.desc is not None:
            if same_task(self.desc, desc):
                return  # the latched description again: no new run
            # a run (or its result) belongs to the first task: keep it
            raise ValueError(
                f"differs from the task already in use ({self.desc['kind']}); "
                f"restart the node to change tasks"
            )
        self.desc = desc
        if self.buffer is not None:
            for m in self.buffer.take_early():  # batches that overtook the description
                self.guarded(TRANSITIONS.name, self._on_transitions)(m)
        self._maybe_start()

    def _on_pi_tr(self, msg):
        # Only a signal that pi_tr exists (the run queries it over RPC), but a malformed
        # one must not start a run that is bound to fail
        wire.decode_pi_tr(msg, self.desc)  # columns and actions once the task is known
        self.pi_tr_ready = True
        self._maybe_start()

    def _on_transitions(self, msg):
        if self.desc is None:  # decoded (validated) once the task is known
            self.buffer.hold_early(msg)
            return
        rows, first = wire.decode_transitions(msg, self.desc)
        with self.lock:
            self.buffer.add(rows, first)
        self._maybe_start()

    def _ready(self):
        missing = []
        if self.desc is None:
            missing.append("task description")
        if self.buffer is not None:
            with self.lock:
                full, have = self.buffer.full, self.buffer.count
            if not full:
                missing.append(f"transitions ({have}/{self.config.samples})")
        if self.mode == "transfer" and not self.pi_tr_ready:
            missing.append("pi_tr")
        return missing

    def _maybe_start(self):
        if (self.armed or self.get_parameter("autostart").value) and not self._ready():
            self.armed = False
            self.start()

    def start(self) -> bool:
        """Start a run in a worker thread; False if one is running."""
        with self.lock:
            if self.thread is not None and self.thread.is_alive():
                return False
            self.thread = threading.Thread(target=self._run_logged, daemon=True, name="fvi-run")
            self.thread.start()
            return True

    def _run_srv(self, _req, resp):
        missing = self._ready()
        if missing:
            self.armed = True  # _maybe_start runs it as soon as the inputs are there
            resp.success, resp.message = True, f"starts when {missing} arrive"
        elif not self.start():
            resp.success, resp.message = False, "a run is in progress"
        else:
            resp.success, resp.message = True, f"{self.mode} run started"
        return resp

    # -- the run ------------------------------------------------------------------------
    def _run_logged(self):
        try:
            self._run()
        except Exception as exc:  # noqa: BLE001 - reported on ~/result; the node keeps serving
            self.get_logger().error(f"{self.mode} run failed: {exc}")
            self.result_pub.publish(
                wire.encode_json({"mode": self.mode, "error": str(exc), "run_id": self.run_id})
            )

    def _progress(self, t0):
        def cb(outer, backups, delta, psi):
            self.progress_pub.publish(
                wire.encode_json(
                    {
                        "mode": self.mode,
                        "outer": outer,
                        "backups": backups,
                        "delta": delta,
                        "seconds": time.perf_counter() - t0,
                    }
                )
            )
            self.get_logger().info(
                f"outer iteration {outer}: {backups} backups, max|dPsi| {delta:.3g}"
            )

        return cb

    def _run(self):
        system = RemoteSystem(
            self.desc, self.model, allow=self.allowed_kinds, rollout_client=self.rollouts
        )
        seed, n = self.config.seed, self.config.samples
        t0 = time.perf_counter()
        if self.mode == "source":
            setup = make_setup(self.config, source=system)
            fvi = experiment.learn_source_policy(setup, seed, callback=self._progress(t0))
            ev = experiment.evaluate_source(setup, fvi, seed)
            psi = fvi.psi_
            result = {
                "source_final_reward": ev["final_reward"],
                "source_mean_reward": ev["mean_reward"],
                "source_return": ev["return"],
                "source_score": ev["score"],
                "source_score_metric": system.score_metric,
                "source_iterations": fvi.n_outer_,
                "source_backups": fvi.n_iter_,
                "source_converged": fvi.converged_,
                "source_stop_reason": fvi.stop_reason_,
                "source_seconds": fvi.fit_seconds_,
            }
        else:
            setup = make_setup(self.config, target=system)
            planner = None
            if self.buffer is not None:
                with self.lock:
                    rows = self.buffer.rows()
                d = system.state_dim
                planner = experiment.learn_model(setup, rows[:, :d], rows[:, d], rows[:, d + 1 :])
                self.get_logger().info(
                    f"target model learned from {rows.shape[0]} transitions: Algorithms 1 and "
                    f"4 (and the guard) plan on it, the policies are evaluated on the simulator"
                )
            initial, guard = None, None
            if self.mode == "transfer":
                prior = RemotePolicy(self.policy_client)
                if self.config.guard.enabled:  # on what this node plans on
                    guard = experiment.check_transfer(setup, prior, n, seed, model=planner)
                    self.get_logger().info(guard.describe())
                    if not guard.accepted_:
                        prior = experiment.random_prior(setup, n, seed)
            elif self.mode == "no_transfer":
                prior = experiment.random_prior(setup, n, seed)
            else:  # uniform states, no roll-out (Algorithm 1, line 1)
                prior, initial = None, experiment.uniform_samples(setup, n, seed)
            result = experiment.run_arm(
                setup,
                prior,
                n,
                seed,
                setup.evaluation_starts(seed),
                callback=self._progress(t0),
                initial_samples=initial,
                model=planner,
            )
            psi = np.array(result["psi_alg4"])
            result["model"] = self.options.model
            if planner is not None:
                result["model_diagnostics"] = planner.model.diagnostics()
            if guard is not None:
                result.update(guard.diagnostics())
                result["guard_chose"] = "transfer" if guard.accepted_ else "no_transfer"
        self.psi_pub.publish(
            wire.encode_psi(psi, getattr(self.config, self.role).features, self.mode)
        )
        result.update(
            mode=self.mode,
            seed=seed,
            samples=n,
            run_id=self.run_id,
            wall_seconds=time.perf_counter() - t0,
        )
        self.result_pub.publish(wire.encode_json(result))
        metric = system.score_metric
        key = "source_score" if self.mode == "source" else f"alg4_{metric}"
        self.get_logger().info(
            f"{self.mode} done in {result['wall_seconds']:.2f} s: "
            f"{'final-state reward' if metric == 'final_reward' else metric.replace('_', ' ')} "
            f"{result[key]:.3f}"
        )
        if result.get("source_stop_reason", result.get("alg4_stop_reason")) == "diverged":
            self.get_logger().warning(
                f"{self.mode}: the backups diverged (least-squares FVI is no contraction); "
                f"Psi is the last one before: more samples, other features or a smaller gamma"
            )

    def destroy_node(self) -> None:
        for c in (self.model, self.rollouts, self.policy_client):
            if c is not None:
                c.close()
        return super().destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    return run_node(FviNode, argv)


if __name__ == "__main__":
    sys.exit(main())
