"""Does the bag recorder keep up?  Small-message rate and large-batch bandwidth, no drops.

Runs the real ``bag_recorder`` process and a publisher process on an isolated
ROS domain (localhost discovery) and measures, from the recorded bag itself:

* phase ``small``: ``std_msgs/UInt64`` counters offered at 1.1 x 2000 msg/s;
* phase ``large``: 1 MiB ``std_msgs/Float64MultiArray`` batches offered at
  1.1 x 50 MB/s.

``--offer F`` changes the 1.1 (e.g. ``--offer 10`` floods to find the ceiling;
drops are then expected once the offer exceeds what the machine can carry).

Every message carries its sequence number (UInt64 ``data``, the batches'
``layout.data_offset``), so drops, duplicates and reordering are counted
exactly.  The recorded rate is ``recorded messages / span of their receive
times``; the ratio is against the target measured in the same run.  Exit code 1
if a phase misses its target or drops anything.

Usage::

    .venv/bin/python bench/bench_bag.py [--seconds 4] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import shutil
import struct
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SMALL_TARGET = 2000.0  # msgs/s
LARGE_TARGET = 50e6  # bytes/s
LARGE_DOUBLES = 128 * 1024  # 1 MiB of float64 per batch


# ------------------------------------------------------------------ publisher process


def _publisher(args) -> int:
    import numpy as np
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray, UInt64

    rclpy.init()
    node = Node("bench_publisher")
    small = node.create_publisher(
        UInt64, "/bench/small", QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
    )
    large = node.create_publisher(
        Float64MultiArray,
        "/bench/large",
        QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE),
    )
    deadline = time.monotonic() + 20
    while small.get_subscription_count() == 0 or large.get_subscription_count() == 0:
        if time.monotonic() > deadline:
            print("publisher: recorder never subscribed", file=sys.stderr)
            return 2
        rclpy.spin_once(node, timeout_sec=0.02)
    report = {}

    def paced(rate, seconds, send):
        period = 1.0 / rate
        start = time.perf_counter()
        count = int(rate * seconds)
        for i in range(count):
            due = start + i * period
            now = time.perf_counter()
            if due > now:
                time.sleep(due - now)
            send(i)
        return count, time.perf_counter() - start

    # Small: serialize per message (what a real node does).
    msg = UInt64()

    def send_small(i):
        msg.data = i
        small.publish(msg)

    count, elapsed = paced(SMALL_TARGET * args.offer, args.seconds, send_small)
    small.wait_for_all_acked(rclpy.duration.Duration(seconds=30))
    report["small"] = {"sent": count, "seconds": elapsed}

    # Large: a real controller would fill the array from numpy; serialize it once and
    # stamp the sequence into layout.data_offset (CDR bytes 8..12) so the publisher's
    # own Python cost does not limit what is offered.
    batch = Float64MultiArray()
    batch.data = np.random.default_rng(0).standard_normal(LARGE_DOUBLES)
    template = bytearray(serialize_message(batch))
    size = len(template)

    def send_large(i):
        struct.pack_into("<I", template, 8, i)
        large.publish(bytes(template))

    count, elapsed = paced(LARGE_TARGET * args.offer / size, args.seconds, send_large)
    large.wait_for_all_acked(rclpy.duration.Duration(seconds=30))
    report["large"] = {"sent": count, "seconds": elapsed, "bytes": size}
    print(json.dumps(report), flush=True)
    node.destroy_node()
    rclpy.shutdown()
    return 0


# ------------------------------------------------------------------ analysis


def _analyse(bag: Path, topic: str, decode_seq):
    sys.path.insert(0, str(ROOT))
    from cst_ros.bag.reader import iter_raw

    seqs, times, nbytes = [], [], 0
    for message in iter_raw(bag, [topic]):
        seqs.append(decode_seq(message.data))
        times.append(message.log_time)
        nbytes += len(message.data)
    unique = set(seqs)
    span = (max(times) - min(times)) / 1e9 if len(times) > 1 else float("nan")
    out_of_order = sum(1 for a, b in zip(seqs, seqs[1:]) if b < a)
    return {
        "recorded": len(seqs),
        "unique": len(unique),
        "duplicates": len(seqs) - len(unique),
        "max_seq": max(seqs) if seqs else -1,
        "span_s": span,
        "bytes": nbytes,
        "out_of_order": out_of_order,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0, help="length of each phase")
    parser.add_argument(
        "--offer",
        type=float,
        default=1.1,
        help="offered load as a multiple of the targets (default 1.1)",
    )
    parser.add_argument(
        "--keep",
        type=Path,
        help="write the bag into this directory and keep it (default: a "
        "temporary directory, removed afterwards)",
    )
    parser.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publisher:
        return _publisher(args)

    python = sys.executable
    env = dict(os.environ)
    env.update(
        # $ROS_DOMAIN_ID if set (to stay inside a range of one's own), else a random one
        ROS_DOMAIN_ID=os.environ.get("ROS_DOMAIN_ID") or str(random.randint(120, 200)),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")])),
    )
    workdir = Path(tempfile.mkdtemp(prefix="bench_bag_")) if args.keep is None else args.keep
    workdir.mkdir(parents=True, exist_ok=True)
    bag = workdir / "bench.mcap"
    if bag.exists():
        bag.unlink()
    sys.path.insert(0, str(ROOT))
    from cst_ros.ros.supervisor import Supervisor

    # recorder and publisher under the one supervisor (own process groups, nothing left)
    with Supervisor(env=env, discovery_range=None, output=sys.stderr) as sup:
        sup.start(
            "recorder",
            [
                python,
                "-m",
                "cst_ros.bag.recorder",
                "--ros-args",
                "-p",
                f"output:={bag}",
                "-p",
                "include:=^/bench/",
                "--log-level",
                "warn",
            ],
            cwd=str(ROOT),
        )
        cmd = [python, __file__, "--publisher", "--seconds", str(args.seconds)]
        code, out = sup.run_to_end(
            "publisher", [*cmd, "--offer", str(args.offer)], timeout=120, cwd=str(ROOT)
        )
        if code != 0:
            print(f"publisher failed with exit code {code}: {out[-2000:]}", file=sys.stderr)
            return 1
        # the report is the last JSON line (stderr's log lines come in the same stream)
        sent = json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])
        # CPU time of the recorder alone (the publisher was reaped before): a measure of
        # its cost per message that does not depend on what else the machine is doing
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        recorder_code = sup.stop(["recorder"])["recorder"]
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    if recorder_code != 0:
        print(f"recorder exited with {recorder_code}", file=sys.stderr)
        return 1

    small = _analyse(bag, "/bench/small", lambda d: struct.unpack_from("<Q", d, 4)[0])
    large = _analyse(bag, "/bench/large", lambda d: struct.unpack_from("<I", d, 8)[0])
    small_rate = small["recorded"] / small["span_s"]
    large_rate = large["bytes"] / large["span_s"]
    rows = [
        (
            "small UInt64",
            sent["small"]["sent"],
            small,
            small_rate,
            SMALL_TARGET,
            "msgs/s",
            sent["small"]["sent"] / sent["small"]["seconds"],
        ),
        (
            "large 1 MiB Float64MultiArray",
            sent["large"]["sent"],
            large,
            large_rate / 1e6,
            LARGE_TARGET / 1e6,
            "MB/s",
            sent["large"]["sent"] * sent["large"]["bytes"] / sent["large"]["seconds"] / 1e6,
        ),
    ]
    ok = True
    print(f"bag: {bag} ({bag.stat().st_size / 1e6:.1f} MB on disk)")
    for name, count, result, rate, target, unit, offered in rows:
        drops = count - result["unique"]
        ratio = rate / target
        ok &= drops == 0 and result["duplicates"] == 0 and ratio >= 1.0
        extra = f", {result['recorded'] / result['span_s']:.1f} msgs/s" if unit == "MB/s" else ""
        print(
            f"{name:32s} sent {count:6d}  recorded {result['recorded']:6d}  "
            f"drops {drops}  duplicates {result['duplicates']}  "
            f"out-of-order {result['out_of_order']}  offered {offered:8.1f} {unit}  "
            f"recorded {rate:8.1f} {unit}{extra}  target {target:.0f} {unit}  "
            f"ratio {ratio:.2f}"
        )
    total = small["bytes"] + large["bytes"]
    count = small["recorded"] + large["recorded"]
    print(
        f"recorder CPU {cpu:.2f} s for {count} messages, {total / 1e6:.0f} MB: "
        f"{cpu / count * 1e6:.1f} us/message (both phases)"
    )
    print("PASS" if ok else "FAIL")
    if args.keep is None:
        shutil.rmtree(workdir, ignore_errors=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
