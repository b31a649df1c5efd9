"""Count messages on some topics (what a bag player delivers), then print JSON.

``python listener.py --expect /chatter=std_msgs/msg/String=50 ...`` subscribes
to each topic (reliable; transient-local for ``=latched`` topics so latched
samples are received), and exits once every expected
count is reached or ``--timeout`` passes.  For each topic it reports the
count, the first and last payload strings (for ``std_msgs/String``) and the
durability the publisher offers, read from the graph while it is alive.
"""

import argparse
import importlib
import json
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--expect", nargs="+", required=True, metavar="TOPIC=TYPE=COUNT[=latched]")
    parser.add_argument("--timeout", type=float, default=15.0)
    args = parser.parse_args()
    rclpy.init()
    node = Node("bag_test_listener")
    report = {}
    expected = {}
    for spec in args.expect:
        topic, type_name, count, *flags = spec.split("=")
        latched = "latched" in flags
        package, namespace, name = type_name.split("/")
        cls = getattr(importlib.import_module(f"{package}.{namespace}"), name)
        expected[topic] = int(count)
        report[topic] = {"count": 0, "first": None, "last": None, "durability": None}

        def callback(msg, _topic=topic):
            entry = report[_topic]
            entry["count"] += 1
            text = getattr(msg, "data", None)
            if isinstance(text, str):
                entry["first"] = entry["first"] if entry["first"] is not None else text
                entry["last"] = text
            if entry["durability"] is None:
                infos = node.get_publishers_info_by_topic(_topic)
                entry["durability"] = sorted({i.qos_profile.durability.name for i in infos})

        node.create_subscription(
            cls,
            topic,
            callback,
            QoSProfile(
                depth=1000,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL
                if latched
                else DurabilityPolicy.VOLATILE,
            ),
        )
    print("LISTENING", flush=True)
    deadline = time.monotonic() + args.timeout
    while time.monotonic() < deadline and any(report[t]["count"] < n for t, n in expected.items()):
        rclpy.spin_once(node, timeout_sec=0.05)
    print(json.dumps(report), flush=True)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
