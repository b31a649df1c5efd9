"""The bag check tells a run's own RPC requests from those of clients outside the run.

Built bags (no graph): the run's processes report their clients' request-id uuids with
their sent counts; requests of other uuids are foreign traffic -- reported, not a
problem, and never allowed to hide a loss of the run's own requests.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from rclpy.serialization import serialize_message  # noqa: E402

from cst_ros.bag.counts import RECORDER_METADATA, check, summary_line  # noqa: E402
from cst_ros.bag.writer import BagWriter  # noqa: E402
from cst_ros.ros.arrays import batch_to_msg  # noqa: E402
from cst_ros.ros.messages import encode_diagnostics  # noqa: E402

OURS, THEIRS = "a" * 32, "b" * 32
REQ, REP = "/pi_tr/request", "/pi_tr/reply"
BATCH = "std_msgs/msg/Float64MultiArray"


def _rpc(uuid, seq):
    return serialize_message(batch_to_msg(np.ones((2, 3)), tags=[f"request_id:{uuid}:{seq}"]))


def _bag(
    path,
    *,
    ours_sent,
    ours_recorded,
    foreign_recorded,
    foreign_answered,
    unreported_replies=0,
    publishers=None,
):
    """A run of two processes: a client (``ours_sent`` requests) and the server (a reply to
    every request it got: the run's and ``foreign_answered`` foreign ones)."""
    t = 1_000_000_000
    bag = BagWriter(path, compression="none")
    for seq in range(ours_recorded):
        bag.write(REQ, BATCH, _rpc(OURS, seq), t + seq)
    for seq in range(foreign_recorded):
        bag.write(REQ, BATCH, _rpc(THEIRS, seq), t + 100 + seq)
    replies = [(OURS, s) for s in range(ours_sent)] + [
        (THEIRS, s) for s in range(foreign_answered)
    ]
    for i, (uuid, seq) in enumerate(replies):
        bag.write(REP, BATCH, _rpc(uuid, seq), t + 200 + i)
    for i in range(unreported_replies):
        bag.write(REP, BATCH, _rpc("c" * 32, i), t + 250 + i)
    reports = [
        ("/client", {REQ: f"{ours_sent} {t}", f"clients {REQ}": OURS}),
        ("/server", {REP: f"{len(replies)} {t + 200}"}),
    ]
    for pid, (name, values) in enumerate(reports):
        msg = encode_diagnostics(
            name, "final", {"run_id": "run-1", **values}, hardware_id=f"pid {pid}"
        )
        bag.write(
            "/cst_ros/sent", "diagnostic_msgs/msg/DiagnosticArray", serialize_message(msg), t + 300
        )
    bag.add_metadata(
        RECORDER_METADATA,
        {
            "complete": "true",
            "messages_received": str(bag.message_count),
            "messages_written": str(bag.message_count),
            "messages_lost": "0",
            "lost_by_topic": "{}",
            "subscribed_ns": json.dumps({REQ: 0, REP: 0}),
            "matched_ns": "{}",
            "publishers": json.dumps(publishers or {}),
            "write_error": "",
        },
    )
    bag.close()
    return str(path)


def test_foreign_requests_are_reported_and_do_not_fail_the_check(tmp_path):
    path = _bag(
        tmp_path / "a.mcap", ours_sent=5, ours_recorded=5, foreign_recorded=7, foreign_answered=9
    )
    result = check(path)
    assert result["problems"] == [], result["problems"]
    assert result["topics"][REQ] == {"sent": 5, "recorded": 5, "early": False}
    # 9 foreign requests were answered, 7 of them are in the bag
    assert result["foreign"] == {REQ: {"messages": 7, "clients": 1, "unrecorded": 2}}
    line = summary_line(result)
    assert line.startswith("complete: 0 lost")
    assert (
        "foreign traffic, not of this run: 7 message(s) from 1 client(s) on /pi_tr/request" in line
    )
    assert "(+2 answered but not recorded)" in line


def test_foreign_requests_do_not_hide_a_lost_request_of_the_run(tmp_path):
    # one of the run's 5 requests is missing; 3 foreign ones would cover it by count
    path = _bag(
        tmp_path / "b.mcap", ours_sent=5, ours_recorded=4, foreign_recorded=3, foreign_answered=3
    )
    result = check(path)
    assert result["problems"] == [f"{REQ}: sent 5, recorded 4"], result["problems"]
    assert result["foreign"][REQ]["messages"] == 3
    assert summary_line(result).startswith(f"NOT PROVEN COMPLETE: {REQ}: sent 5, recorded 4")


def test_without_foreign_traffic_nothing_is_said_about_it(tmp_path):
    path = _bag(
        tmp_path / "c.mcap", ours_sent=4, ours_recorded=4, foreign_recorded=0, foreign_answered=0
    )
    result = check(path)
    assert result["problems"] == [] and result["foreign"] == {}
    assert "foreign" not in summary_line(result)


def test_an_unreported_reply_names_the_publisher_not_of_the_run(tmp_path):
    # a reply nobody reported sending (a reply topic is not split by request id): still a
    # problem, and the line names the node the recorder saw publishing besides the run's
    path = _bag(
        tmp_path / "d.mcap",
        ours_sent=1,
        ours_recorded=1,
        foreign_recorded=0,
        foreign_answered=0,
        unreported_replies=1,
        publishers={REP: ["/server", "/_cst_rpc_server_0123", "/someone_else"]},
    )
    assert check(path)["problems"] == [
        f"{REP}: recorded 2, more than the 1 reported sent "
        "(publisher(s) not of this run: /someone_else)"
    ]
