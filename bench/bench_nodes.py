"""Node-graph benchmarks; ratios are against in-process baselines measured in this run.

    python bench/bench_nodes.py [--queries 1000]

1. pi_tr action query round trip over DDS: single state p50/p99 (target p99 < 5 ms) and a
   10^4-state batch (target < 50 ms), against pi_tr.predict in this process.
2. `cst-ros launch mass_spring` end to end with recording (target < 60 s; issue 16's goal
   <= 3x the library), its bag's size (goal <= 10 MB), and `cst-ros bag evaluate` of its
   bag (target < 10 s), against the core library computing the same seed and sample
   count in this process; and the launch's phases (start-up, run, stop), timed by when
   its progress lines arrived: the start-up alone, against the library's whole run, is a
   floor of the graph's cost.
"""

import argparse
import os
import shutil
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from cst_ros.core.config import config_path, load_parameters  # noqa: E402
from cst_ros.core.experiment import Setup, learn_chi, learn_pi_tr, learn_source_policy, run_seed  # noqa: E402
from cst_ros.launch.graph import GRAPH, node_command  # noqa: E402
from cst_ros.ros.supervisor import Supervisor  # noqa: E402


def percentile_ms(t, q):
    return 1e3 * float(np.percentile(t, q))


def time_queries(client, one, batch, n_queries, batches=20):
    """Seconds of ``n_queries`` single-state and ``batches`` batch queries of ``client``
    (an ArrayRpcClient of /pi_tr), after waiting until pi_tr answers and 50 warm-ups."""
    deadline = time.monotonic() + 120
    while True:  # until pi_tr is built: 'not built yet' error replies before that
        try:
            client.query(one, timeout=10)
            break
        except Exception:  # noqa: BLE001 - RpcError while building
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)
    for _ in range(50):
        client.query(one)
    t = []
    for _ in range(n_queries):
        t0 = time.perf_counter()
        client.query(one)
        t.append(time.perf_counter() - t0)
    tb = []
    for _ in range(batches):
        t0 = time.perf_counter()
        out = client.query(batch, timeout=10)
        tb.append(time.perf_counter() - t0)
    assert out.shape == (len(batch), 1)
    return t, tb


def bench_queries(n_queries):
    params = load_parameters("mass_spring")
    seed, n = params["seed"], params["samples"]
    setup = Setup.from_config(params)
    src = learn_source_policy(setup, seed)
    pi_tr = learn_pi_tr(setup, learn_chi(setup, n, seed), src.policy_, n, seed)
    rng = np.random.default_rng(0)
    one = setup.target.sample_states(rng, 1)
    batch = setup.target.sample_states(rng, 10_000)
    local_one = [time.perf_counter()]
    for _ in range(200):
        pi_tr.predict(one)
        local_one.append(time.perf_counter())
    t_local_one = np.median(np.diff(local_one))
    t0 = time.perf_counter()
    pi_tr.predict(batch)
    t_local_batch = time.perf_counter() - t0

    from cst_ros.ros.rpc import ArrayRpcClient

    supervisor = Supervisor(output=open(os.devnull, "w"))
    path = os.path.abspath(config_path("mass_spring"))
    try:
        for name, module, ns, node, extra in GRAPH:
            if name in ("fvi_transfer", "fvi_no_transfer"):
                continue  # no competing load while we measure
            supervisor.start(name, node_command(module, ns, node, path, extra))
        with ArrayRpcClient("/pi_tr/request", "/pi_tr/reply", domain_id=supervisor.domain_id) as c:
            t, tb = time_queries(c, one, batch, n_queries)
            same = np.array_equal(c.query(batch)[:, 0], pi_tr.predict(batch))
    finally:
        supervisor.stop()
        supervisor.close()
    p50, p99 = percentile_ms(t, 50), percentile_ms(t, 99)
    b50 = percentile_ms(tb, 50)
    print(
        f"[pi_tr query, 1 state] p50 {p50:.2f} ms, p99 {p99:.2f} ms over {n_queries} queries "
        f"(target p99 < 5 ms: {'ok' if p99 < 5 else 'MISSED'}); in-process predict "
        f"{t_local_one * 1e3:.3f} ms -> DDS round trip costs {p50 / (t_local_one * 1e3):.1f}x"
    )
    print(
        f"[pi_tr query, 10^4 states] p50 {b50:.1f} ms, max {max(tb) * 1e3:.1f} ms "
        f"(target < 50 ms: "
        f"{'ok' if b50 < 50 else 'MISSED'}); in-process predict {t_local_batch * 1e3:.1f} ms "
        f"-> ratio {b50 / (t_local_batch * 1e3):.2f}x; same actions as in-process: {same}"
    )
    return p99 < 5 and b50 < 50


def bench_launch():
    params = load_parameters("mass_spring")
    t0 = time.perf_counter()
    run_seed(params, params["seed"], [params["samples"]])
    t_core = time.perf_counter() - t0
    work = tempfile.mkdtemp(prefix="bench_nodes_")
    stamps = []  # (seconds since the start, line) of the launch's progress lines
    t0 = time.perf_counter()
    with Supervisor(output=open(os.devnull, "w")) as sup:  # the one supervisor
        cmd = [sys.executable, "-m", "cst_ros.cli", "launch", "mass_spring"]
        rc, out = sup.run_to_end(
            "launch",
            [*cmd, "--name", "bench"],
            timeout=300,
            cwd=work,
            on_line=lambda line: stamps.append((time.perf_counter() - t0, line)),
        )
    t = time.perf_counter() - t0
    ok = rc == 0
    print(
        f"[cst-ros launch mass_spring] {t:.1f} s end to end incl. recording, exit "
        f"{rc} (target < 60 s: {'ok' if ok and t < 60 else 'MISSED'}); the same "
        f"seed in-process with the core library {t_core:.1f} s -> the node graph costs "
        f"{t / t_core:.1f}x (issue 16's goal <= 3x: {'met' if t <= 3 * t_core else 'missed'})"
    )
    if not ok:
        print(out[-4000:])
        return False
    # the launch's phases, from when its progress lines arrived: the start-up alone is
    # what the graph costs before any of the library's work can begin
    up = next((s for s, line in stamps if line.startswith("every node is up and matched")), None)
    done = max((s for s, line in stamps if line.strip().endswith(" done")), default=None)
    if up is None or done is None:
        print("[its phases] not found in the launch's output (its progress lines changed?)")
        return False
    print(
        f"[its phases] start until every node is up and matched {up:.1f} s "
        f"({up / t_core:.1f}x the library's whole run), the run until the last arm is "
        f"done {done - up:.1f} s ({(done - up) / t_core:.1f}x), the table, the stop and "
        f"the bag check {t - done:.1f} s"
    )
    bag = os.path.join(work, "runs", "bench", "bench.mcap")
    mb = os.path.getsize(bag) / 1e6
    print(f"[bag of that run] {mb:.1f} MB (goal <= 10 MB: {'met' if mb <= 10 else 'missed'})")
    t0 = time.perf_counter()
    with Supervisor(output=open(os.devnull, "w")) as sup:
        code, _ = sup.run_to_end(
            "evaluate", [sys.executable, "-m", "cst_ros.cli", "bag", "evaluate", bag], timeout=300
        )
    te = time.perf_counter() - t0
    verdict = "ok" if code == 0 and te < 10 else "MISSED"
    print(
        f"[cst-ros bag evaluate] {te:.1f} s for the default run "
        f"({mb:.1f} MB bag), exit {code} "
        f"(target < 10 s: {verdict}); "
        f"{te / t_core:.1f}x the in-process computation it repeats"
    )
    shutil.rmtree(work, ignore_errors=True)
    return t < 60 and code == 0 and te < 10


def main():
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--queries", type=int, default=1000, help="single-state queries timed")
    a = ap.parse_args()
    ok = bench_queries(a.queries)
    ok &= bench_launch()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
