"""Does an overloaded RPC server say so?  Real queries next to a flood of large requests.

Starts test/ros_helpers/rpc_server.py on an isolated domain. A flood publisher sends
(10^4, 4) requests at ~100 Hz whose first row makes the handler take 40 ms (4x what the
server can do), while a real client sends one (1, 4) query every 0.25 s with a 5 s
timeout. Expected: no real query times out; each is either answered (after at most the
queue of 64 x 40 ms) or told ``busy: ...`` at once; the server logs a few throttled lines,
not one per refused request. Exit code 1 if a real query times out.

Usage::

    .venv/bin/python bench/bench_rpc_backpressure.py [--seconds 20]
"""

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    args = ap.parse_args()
    from cst_ros.ros.supervisor import Supervisor, pick_domain_id

    log = REPO / "runs" / "bench_rpc_backpressure_server.log"
    log.parent.mkdir(exist_ok=True)
    supervisor = Supervisor(domain_id=pick_domain_id(), output=open(log, "w"))
    os.environ["ROS_DOMAIN_ID"] = str(supervisor.domain_id)
    from std_msgs.msg import Float64MultiArray

    from cst_ros.ros.arrays import batch_to_msg
    from cst_ros.ros.background import BackgroundNode
    from cst_ros.ros.rpc import ArrayRpcClient, RpcError, rpc_qos

    supervisor.start(
        "echo",
        [
            sys.executable,
            str(REPO / "test" / "ros_helpers" / "rpc_server.py"),
            "--ros-args",
            "-r",
            "__ns:=/bench",
            "-r",
            "__node:=echo",
        ],
    )
    flood_node = BackgroundNode("_bench_flood")
    pub = flood_node.node.create_publisher(Float64MultiArray, "/bench/query", rpc_qos())
    big = np.random.default_rng(0).normal(size=(10_000, 4))
    big[0, :2] = (-555.0, 0.04)  # rpc_server.py: sleep 40 ms
    stop, sent = threading.Event(), [0]

    def flood():
        while not stop.is_set():
            pub.publish(batch_to_msg(big, tags=[f"request_id:flood:{sent[0]}"]))
            sent[0] += 1
            time.sleep(0.01)

    answered, busy, timeouts = [], [], 0
    try:
        with ArrayRpcClient("/bench/query", "/bench/reply") as client:
            assert client.wait_for_server(30), "server did not start"
            thread = threading.Thread(target=flood)
            thread.start()
            end = time.monotonic() + args.seconds
            while time.monotonic() < end:
                t0 = time.monotonic()
                try:
                    client.query(np.ones((1, 4)), timeout=5.0)
                    answered.append(time.monotonic() - t0)
                except RpcError as exc:
                    if not exc.reason.startswith("busy"):
                        raise
                    busy.append(time.monotonic() - t0)
                except TimeoutError:
                    timeouts += 1
                time.sleep(0.25)
            stop.set()
            thread.join()
    finally:
        flood_node.close()
        supervisor.stop()
        supervisor.close()
    lines = sum("busy:" in ln for ln in open(log))
    a, b = np.array(answered or [np.nan]), np.array(busy or [np.nan])
    print(
        f"flood: {sent[0]} requests of (10^4, 4) in {args.seconds:g} s, 40 ms each (4x overload)"
    )
    print(
        f"real queries: {len(answered)} answered (p50 {np.median(a) * 1e3:.0f} ms, max "
        f"{np.max(a) * 1e3:.0f} ms), {len(busy)} busy (max {np.max(b) * 1e3:.0f} ms), "
        f"{timeouts} timed out"
    )
    print(f"server log: {lines} 'busy' line(s) for {sent[0]} requests")
    return 1 if timeouts else 0


if __name__ == "__main__":
    sys.exit(main())
