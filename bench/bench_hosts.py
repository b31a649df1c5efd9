"""pi_tr query latency across hosts against the same host, measured in one run.

    sudo python bench/bench_hosts.py [--queries 1000]

Two Linux network namespaces on one bridge stand for two hosts (test/netns_helpers.py;
needs root). The graph without the target FVI arms runs on host "models" with
`--network subnet` (what a host of a run on several hosts uses); the same query client
then runs twice, as a process on host "models" (same host as the nodes)
and on host "learners" (UDP through the veth pairs and bridge), each timing single-state
queries (p50/p99) and 10^4-state batches of /pi_tr/request. The ratio is across / same.
The veth pair has no bandwidth or delay limit: this is the cost of the network stack and
DDS's UDP path, not of a real cable.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "test"))
sys.path.insert(0, os.path.join(ROOT, "bench"))


def client(domain_id, n_queries):
    """Time queries of the running transfer node; prints one JSON line."""
    from bench_nodes import time_queries

    from cst_ros.core.config import load_parameters
    from cst_ros.core.experiment import Setup
    from cst_ros.ros.rpc import ArrayRpcClient

    setup = Setup.from_config(load_parameters("mass_spring"))
    rng = np.random.default_rng(0)
    one = setup.target.sample_states(rng, 1)
    batch = setup.target.sample_states(rng, 10_000)
    with ArrayRpcClient("/pi_tr/request", "/pi_tr/reply", domain_id=domain_id) as c:
        t, tb = time_queries(c, one, batch, n_queries)
    print(json.dumps({"one": t, "batch": tb}))


def main():
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--queries", type=int, default=1000, help="single-state queries timed")
    ap.add_argument("--client", type=int, metavar="DOMAIN", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.client is not None:
        client(a.client, a.queries)
        return 0

    from netns_helpers import Hosts, cannot_make_namespaces

    from cst_ros.core.config import config_path
    from cst_ros.launch.graph import GRAPH, node_command
    from cst_ros.ros.network import network_env
    from cst_ros.ros.supervisor import Supervisor

    why_not = cannot_make_namespaces()
    if why_not:
        print(f"cannot run: {why_not}")
        return 2
    path = os.path.abspath(config_path("mass_spring"))
    figures = {}
    with Hosts(["models", "learners"]) as hosts:
        log = open(os.path.join(tempfile.gettempdir(), "bench_hosts_nodes.log"), "w")
        sup = Supervisor(output=log, env=network_env("subnet"), discovery_range=None)
        try:
            for name, module, ns, node, extra in GRAPH:
                if name in ("fvi_transfer", "fvi_no_transfer", "fvi_uniform"):
                    continue  # no competing load while we measure
                sup.start(
                    name, hosts.prefix("models") + node_command(module, ns, node, path, extra)
                )
            for where in ("models", "learners"):
                cmd = hosts.prefix(where) + [
                    sys.executable, os.path.abspath(__file__),
                    "--client", str(sup.domain_id), "--queries", str(a.queries),
                ]  # fmt: skip
                done = subprocess.run(
                    cmd, env=sup.env, capture_output=True, text=True, timeout=300, check=False
                )
                if done.returncode != 0:
                    print(f"client on {where} failed (node output: {log.name}):")
                    print(done.stderr[-3000:])
                    return 1
                figures[where] = json.loads(done.stdout.strip().splitlines()[-1])
        finally:
            sup.close()

    def ms(t, q):
        return 1e3 * float(np.percentile(t, q))

    same, across = figures["models"], figures["learners"]
    print(f"pi_tr queries, {a.queries} single-state and 20 batches of 10^4 states")
    print(f"{'':<28} {'1 state p50':>12} {'p99':>8} {'10^4 p50':>10} {'p99':>8}  (ms)")
    for label, f in (("same host", same), ("across hosts (veth, bridge)", across)):
        print(
            f"{label:<28} {ms(f['one'], 50):>12.2f} {ms(f['one'], 99):>8.2f} "
            f"{ms(f['batch'], 50):>10.1f} {ms(f['batch'], 99):>8.1f}"
        )
    print(
        f"ratio across / same: 1 state p50 {ms(across['one'], 50) / ms(same['one'], 50):.2f}x, "
        f"p99 {ms(across['one'], 99) / ms(same['one'], 99):.2f}x; 10^4 states p50 "
        f"{ms(across['batch'], 50) / ms(same['batch'], 50):.2f}x"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
