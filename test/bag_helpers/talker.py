"""Publish a known set of messages for the recorder tests, then print what was sent.

Run as ``python talker.py --count N ...``.  It publishes a latched topic first
(before any recorder exists), then waits -- on graph events, not sleeps -- until
a subscriber (the recorder) matched every publisher, and sends: service calls
with introspection, /rosout lines, N messages on /chatter, /joint_states and
/diagnostics, a best-effort topic, and a topic that only appears afterwards.
Every reliable publisher is waited on until the subscriber acknowledged all
samples, so the recorder has them when this process prints its JSON summary on
stdout and exits.
"""

import argparse
import json
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_system_default,
)
from rclpy.service_introspection import ServiceIntrospectionState
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import SetBool

SERVICE = "/bag_test/set_flag"


def wait_until(node, condition, timeout, what):
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            print(f"talker: timed out waiting for {what}", file=sys.stderr)
            sys.exit(2)
        rclpy.spin_once(node, timeout_sec=0.02)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--count", type=int, default=50)
    parser.add_argument("--late-count", type=int, default=5)
    parser.add_argument("--service-calls", type=int, default=3)
    parser.add_argument("--log-lines", type=int, default=3)
    parser.add_argument("--marker", default="bag-test-marker")
    parser.add_argument("--only-chatter", action="store_true")
    parser.add_argument("--timeout", type=float, default=15.0)
    args = parser.parse_args()

    rclpy.init()
    node = Node("bag_test_talker")
    sent = {}
    latched_qos = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    reliable = QoSProfile(
        depth=1000, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE
    )
    pubs = {}

    def publisher(topic, cls, qos):
        pubs[topic] = node.create_publisher(cls, topic, qos)
        sent.setdefault(topic, 0)
        return pubs[topic]

    chatter = publisher("/chatter", String, reliable)
    if not args.only_chatter:
        latched = publisher("/robot_description", String, latched_qos)
        latched.publish(String(data='<robot name="bag_test"/>'))
        sent["/robot_description"] = 1
        joints = publisher("/joint_states", JointState, reliable)
        diagnostics = publisher("/diagnostics", DiagnosticArray, reliable)
        best_effort = node.create_publisher(
            Float64MultiArray,
            "/best_effort",
            QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT),
        )
        server = node.create_service(
            SetBool, SERVICE, lambda req, resp: setattr(resp, "success", req.data) or resp
        )
        server.configure_introspection(
            node.get_clock(), qos_profile_system_default, ServiceIntrospectionState.CONTENTS
        )
        client = node.create_client(SetBool, SERVICE)
        client.configure_introspection(
            node.get_clock(), qos_profile_system_default, ServiceIntrospectionState.CONTENTS
        )
    print("LATCHED", flush=True)

    # The recorder subscribes once it sees our publishers: wait for that match.
    wait_until(
        node,
        lambda: all(p.get_subscription_count() > 0 for p in pubs.values()),
        args.timeout,
        "the recorder to subscribe",
    )
    if not args.only_chatter:
        wait_until(
            node,
            lambda: (
                node.count_subscribers(SERVICE + "/_service_event") > 0
                and best_effort.get_subscription_count() > 0
            ),
            args.timeout,
            "the recorder to subscribe to service events",
        )
        wait_until(node, client.service_is_ready, args.timeout, "the service")
        for i in range(args.service_calls):
            future = client.call_async(SetBool.Request(data=bool(i % 2)))
            wait_until(node, future.done, args.timeout, "a service response")
        # Both client and server publish two events per call.
        sent[SERVICE + "/_service_event"] = 4 * args.service_calls
        for i in range(args.log_lines):
            node.get_logger().info(f"{args.marker} {i}")

    for i in range(args.count):
        chatter.publish(String(data=f"hello {i}"))
        sent["/chatter"] += 1
        if args.only_chatter:
            continue
        js = JointState(
            name=["cart", "pole"],
            position=[0.1 * i, -0.1 * i],
            velocity=[1.0, 2.0],
            effort=[0.0, float(i)],
        )
        js.header.stamp = node.get_clock().now().to_msg()
        joints.publish(js)
        sent["/joint_states"] += 1
        diagnostics.publish(
            DiagnosticArray(
                status=[
                    DiagnosticStatus(
                        level=DiagnosticStatus.OK,
                        name="bag_test",
                        message=f"ok {i}",
                        values=[KeyValue(key="i", value=str(i))],
                    )
                ]
            )
        )
        sent["/diagnostics"] += 1
        best_effort.publish(Float64MultiArray(data=[float(i)] * 8))
        sent["/best_effort"] = sent.get("/best_effort", 0) + 1

    if not args.only_chatter:
        # A topic that only appears now: the recorder has to notice it on its own.
        late = publisher("/late_topic", String, reliable)
        wait_until(
            node,
            lambda: late.get_subscription_count() > 0,
            args.timeout,
            "the recorder to find the late topic",
        )
        for i in range(args.late_count):
            late.publish(String(data=f"late {i}"))
            sent["/late_topic"] += 1

    for topic, pub in pubs.items():
        if not pub.wait_for_all_acked(rclpy.duration.Duration(seconds=args.timeout)):
            print(f"talker: {topic} not acknowledged", file=sys.stderr)
            sys.exit(3)
    print(json.dumps(sent), flush=True)
    node.destroy_node()
    rclpy.shutdown()


if __name__ == "__main__":
    main()
