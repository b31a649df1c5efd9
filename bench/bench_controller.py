"""controller_node in closed loop with a live simulator: latency, missed periods, CPU.

    python bench/bench_controller.py [--seconds 60] [--rates 10 100] [--experiment mass_spring]

For each control rate (the task's dt set to 1/rate in the simulator and the controller) and
each policy (pi_tr and the greedy policy of an FVI Psi, both learned here by the library
for the experiment's seed and samples and latched on the topics the controller reads), the
simulator steps its live system and the controller answers every joint_states message for
``--seconds``.  Reported from the controller's own diagnostics: commands, missed periods
(a command later than one period after its state), latency p50/p99/max (state received ->
command published); the controller's CPU share over the run (/proc); and the baseline,
measured in this process: the same policy's one action (core.closed_loop.act) alone.
Goal (issue 18): p99 < 2 ms with 0 misses at 100 Hz on this 2-core machine.  The control
subscription had a hidden node, executor and thread of its own for this latency; run
against main's, alternated, it measured no gain the spread shows (docs/benchmarks.md), so
it is on the controller's own executor now.
"""

import argparse
import os
import sys
import tempfile
import time

import numpy as np
import yaml

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "test"))
from common_helpers import Lines  # noqa: E402

from cst_ros.core import experiment as ex  # noqa: E402
from cst_ros.core.closed_loop import act  # noqa: E402
from cst_ros.core.config import ExperimentConfig, config_path, load_parameters  # noqa: E402
from cst_ros.core.features import Features  # noqa: E402
from cst_ros.core.policies import GreedyPolicy  # noqa: E402
from cst_ros.launch.graph import node_command  # noqa: E402
from cst_ros.ros.supervisor import Supervisor, pick_domain_id  # noqa: E402

FVI_NODE = "/bench/fvi"


def cpu_seconds(pid):
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def learn(experiment):
    """pi_tr and an FVI arm's Psi of the experiment (library, its seed and samples)."""
    setup = ex.Setup.from_config(ExperimentConfig.from_yaml(config_path(experiment)))
    cfg, seed, n = setup.config, setup.config.seed, setup.config.samples
    src = ex.learn_source_policy(setup, seed)
    pi_tr = ex.learn_pi_tr(setup, ex.learn_chi(setup, n, seed), src.policy_, n, seed)
    arm = ex.run_arm(setup, pi_tr, n, seed, setup.evaluation_starts(seed))
    return setup, pi_tr, np.array(arm["psi_alg4"]), cfg.target.features


def baseline_us(setup, policy, reps=2000):
    T = setup.target
    s = T.sample_start_states(np.random.default_rng(1), 1)[0]
    for _ in range(100):
        act(policy, T, s)
    t0 = time.perf_counter()
    for _ in range(reps):
        act(policy, T, s)
    return (time.perf_counter() - t0) / reps * 1e6


def run(params_file, rate, policy, seconds, latch):
    """One closed loop; the controller's final diagnostics and its CPU share."""
    from cst_ros.ros.background import BackgroundNode
    from cst_ros.ros.messages import DIAG, latched_qos

    domain = pick_domain_id()
    out = Lines()
    sup = Supervisor(domain_id=domain, output=out)
    probe = BackgroundNode("_bench_latch", domain_id=domain)
    diag, got = {}, []

    def on_diag(msg):
        from cst_ros.ros.messages import decode_diagnostics

        got.append(decode_diagnostics(msg))

    try:
        latch(probe.node)
        import importlib

        pkg, _, cls = DIAG.split("/")
        msg_type = getattr(importlib.import_module(f"{pkg}.msg"), cls)
        probe.node.create_subscription(
            msg_type, "/target/controller/diagnostics", on_diag, latched_qos()
        )
        dt = {"target.system.dt": 1.0 / rate}
        sup.start(
            "simulator",
            node_command(
                "simulator_node",
                "/target",
                "simulator",
                params_file,
                {"role": "target", "publish_transitions": False, **dt},
            ),
        )
        sup.start(
            "controller",
            node_command(
                "controller_node",
                "/target",
                "controller",
                params_file,
                {"role": "target", "policy": policy, **dt},
            ),
        )
        if not out.wait_line("controller", "policy: none -> ", 60):
            raise RuntimeError(f"no policy after 60 s: {out.text()[-2000:]}")
        pid = sup.processes["controller"].pid
        c0, t0 = cpu_seconds(pid), time.monotonic()
        n0 = len(got)
        time.sleep(seconds)  # the measured run itself (nothing to wait for but time)
        cpu = (cpu_seconds(pid) - c0) / (time.monotonic() - t0)
        deadline = time.monotonic() + 5
        while len(got) == n0 and time.monotonic() < deadline:
            time.sleep(0.05)  # the next 1 s diagnostics
        diag = got[-1] or {}
    finally:
        probe.close()
        sup.stop()
        sup.close()
    return diag, cpu


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="closed loop per run (60)")
    ap.add_argument("--rates", type=float, nargs="+", default=[10.0, 100.0], help="Hz")
    ap.add_argument("--experiment", default="mass_spring")
    args = ap.parse_args(argv)

    from std_msgs.msg import Float64MultiArray, String

    from cst_ros.ros.arrays import batch_to_msg
    from cst_ros.ros.messages import encode_json, encode_psi, latched_qos

    setup, pi_tr, psi, features = learn(args.experiment)
    T = setup.target
    greedy = GreedyPolicy(T, Features.for_system(features, T), psi, setup.config.gamma)
    base = {"pi_tr": baseline_us(setup, pi_tr), f"fvi:{FVI_NODE}": baseline_us(setup, greedy)}
    rows = np.column_stack([pi_tr.states_, pi_tr.actions_])
    metric = T.score_metric

    def latch(node):
        node.create_publisher(Float64MultiArray, "/pi_tr", latched_qos()).publish(
            batch_to_msg(rows, tags=["action_set:" + str(T.actions.tolist())])
        )
        node.create_publisher(Float64MultiArray, f"{FVI_NODE}/psi", latched_qos()).publish(
            encode_psi(psi, features, "transfer")
        )
        node.create_publisher(String, f"{FVI_NODE}/result", latched_qos()).publish(
            encode_json({"mode": "transfer", "psi_alg4": psi.tolist(), f"alg4_{metric}": 1.0})
        )

    with tempfile.TemporaryDirectory() as tmp:
        params = load_parameters(args.experiment)
        path = os.path.join(tmp, "p.yaml")
        with open(path, "w") as f:
            yaml.safe_dump({"/**": {"ros__parameters": params}}, f)
        print(
            f"{args.experiment}: {args.seconds:g} s per run; baseline (this process, one "
            f"action): pi_tr {base['pi_tr']:.0f} us, greedy {base[f'fvi:{FVI_NODE}']:.0f} us"
        )
        print(
            f"{'rate':>6} | {'policy':<16} | {'commands':>8} | {'misses':>6} | {'p50 ms':>7} | "
            f"{'p99 ms':>7} | {'max ms':>7} | {'CPU':>5} | p99 / baseline"
        )
        ok = True
        for rate in args.rates:
            for policy in ("pi_tr", f"fvi:{FVI_NODE}"):
                d, cpu = run(path, rate, policy, args.seconds, latch)
                p99 = float(d.get("latency_p99_ms", "nan"))
                print(
                    f"{rate:>6g} | {policy:<16} | {d.get('commands', '?'):>8} | "
                    f"{d.get('misses', '?'):>6} | {float(d.get('latency_p50_ms', 'nan')):>7.3f} | "
                    f"{p99:>7.3f} | {float(d.get('latency_max_ms', 'nan')):>7.3f} | "
                    f"{cpu:>5.1%} | {p99 * 1e3 / base[policy]:.1f}x",
                    flush=True,
                )
                if rate >= 100 and not (p99 < 2.0 and str(d.get("misses")) == "0"):
                    ok = False
        print(f"goal at 100 Hz (p99 < 2 ms, 0 misses): {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
