"""Is every message of a run in its bag?  Sent counts against recorded counts, per topic.

Two records make the proof (see ``msg_docs/bags.md``):

* the recorder's ``cst_ros_recorder`` metadata record (written whole by its clean stop,
  absent when it was killed): messages received, written, reported lost by the
  middleware, and when it subscribed to each topic;
* the ``/cst_ros/sent`` reports of every cst_ros process (:mod:`cst_ros.ros.sent`):
  per topic, how many messages its publishers sent and when the first one went out.

A topic whose first message was sent after the launch's start gate must be in the bag
completely; one that started earlier (``joint_states`` streams from a simulator's start)
can only be checked for "not more than sent" (without a gate: after the recorder
subscribed and a publisher last matched it).  Decoding the reports needs rclpy.
"""

from __future__ import annotations

import json
import os
from typing import Any

from .reader import BagError, TruncatedBagError, bag_info, iter_raw

RECORDER_METADATA = "cst_ros_recorder"
SENT_TOPIC = "/cst_ros/sent"


def recorder_metadata(info: dict[str, Any]) -> dict[str, Any] | None:
    """The recorder's record from :func:`bag_info` output, decoded, or None."""
    raw = info.get("metadata", {}).get(RECORDER_METADATA)
    if not raw or raw.get("complete") != "true":
        return None
    out: dict[str, Any] = {}
    for key, value in raw.items():
        if key in ("lost_by_topic", "subscribed_ns", "matched_ns"):
            out[key] = json.loads(value)
        elif key.startswith("messages_"):
            out[key] = int(value)
        else:
            out[key] = value
    return out


def _reports(path, allow_truncated):
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message

    last: dict[str, Any] = {}  # status name + pid -> latest status
    for m in iter_raw(path, topics=[SENT_TOPIC], allow_truncated=allow_truncated):
        for status in deserialize_message(m.data, DiagnosticArray).status:
            key = f"{status.name} ({status.hardware_id})"
            values = {
                kv.key: kv.value for kv in status.values if not kv.key.startswith("matched ")
            }
            last[key] = {
                "final": status.message == "final",
                "run_id": values.pop("run_id", ""),
                "topics": {t: tuple(int(x) for x in v.split()) for t, v in values.items()},
            }
    return last


def _experiment(path, allow_truncated):
    """(node names whose counts the bag must hold, start gate time [ns]) from the last
    /cst_ros/experiment message; None where unknown."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import String

    names = started = None
    for m in iter_raw(path, topics=["/cst_ros/experiment"], allow_truncated=allow_truncated):
        try:
            data = json.loads(deserialize_message(m.data, String).data)
        except ValueError:
            continue
        if isinstance(data, dict) and isinstance(data.get("reporters"), list):
            names = [str(n) for n in data["reporters"]]
        if isinstance(data, dict) and isinstance(data.get("started_ns"), int):
            started = data["started_ns"]
    return names, started


def check(path: str | os.PathLike, run_id: str | None = None) -> dict[str, Any]:
    """Compare what was sent with what the bag holds.

    Returns
    -------
    dict
        ``truncated`` (bool), ``recorder`` (its metadata or None), ``lost`` (messages the
        middleware reported lost, None if unknown), ``reporters``, ``final_reporters``,
        ``foreign_reporters`` (reports of another run id), ``topics`` (topic ->
        ``{sent, recorded, early}``), ``missing`` / ``extra`` (topics with fewer / more
        messages than sent; early topics only count if more), ``rpc`` (request topic ->
        ``[requests, replies]``), ``problems`` (list of one-line texts; empty = proven
        complete) and ``counts`` (recorded count of every topic).
    """
    truncated = False
    try:
        info = bag_info(path)
        counts = {t["name"]: t["count"] for t in info["topics"]}
        recorder = recorder_metadata(info)
    except TruncatedBagError as err:
        truncated, recorder = True, None
        result = err.scan
        counts = {}
        for cid, n in result.channel_counts.items():
            topic = result.channels[cid].topic if cid in result.channels else f"#{cid}"
            counts[topic] = counts.get(topic, 0) + n
    reports = _reports(path, truncated)
    if run_id is None:
        run_id = next((r["run_id"] for r in reports.values() if r["run_id"]), "")
    ours = {k: r for k, r in reports.items() if r["run_id"] == run_id}
    foreign = sorted(k for k in reports if k not in ours)
    sent: dict[str, list] = {}
    for r in ours.values():
        for topic, (n, first) in r["topics"].items():
            entry = sent.setdefault(topic, [0, first])
            entry[0] += n
            entry[1] = min(entry[1], first)
    # With a start gate (cst-ros launch) only what went out before it is exempt: the
    # recorder was subscribed to every topic then, and a topic that appears later must be
    # caught in full too. Without one, the later of subscription and last publisher match:
    # a volatile publisher sends only to the readers it has matched.
    expected, started = _experiment(path, truncated)
    subscribed = dict((recorder or {}).get("subscribed_ns", {}))
    for topic, ns in (recorder or {}).get("matched_ns", {}).items():
        subscribed[topic] = max(ns, subscribed.get(topic, 0))
    if started is not None:
        subscribed = {t: started for t in sent}
    topics, missing, extra = {}, [], []
    for topic, (n, first) in sorted(sent.items()):
        recorded = counts.get(topic, 0)
        sub = subscribed.get(topic)
        early = sub is not None and first < sub
        topics[topic] = {"sent": n, "recorded": recorded, "early": early}
        if recorded > n:
            extra.append(topic)
        elif recorded < n and not early:
            missing.append(topic)
    rpc = {
        t: [c, counts.get(t[: -len("request")] + "reply", 0)]
        for t, c in sorted(counts.items())
        if t.endswith("/request")
    }
    problems = []
    lost = None if recorder is None else recorder.get("messages_lost", 0)
    if truncated:
        problems.append(
            "the bag was cut (the recorder did not finish it): "
            "loss unknown; `cst-ros bag recover` it"
        )
    elif recorder is None:
        problems.append(
            f"no {RECORDER_METADATA} metadata (not recorded by a cst_ros "
            "recorder that stopped cleanly): loss unknown"
        )
    else:
        if lost:
            problems.append(
                f"the recorder reported {lost} message(s) lost: "
                + ", ".join(
                    f"{t} {n}" for t, n in sorted(recorder.get("lost_by_topic", {}).items())
                )
            )
        if recorder.get("write_error"):
            problems.append(f"writing stopped early: {recorder['write_error']}")
    if not ours:
        problems.append(f"no {SENT_TOPIC} reports in the bag: sent counts unknown")
    if expected:
        have = {k.split(" (")[0] for k in ours}
        silent = [n for n in expected if n not in have]
        if silent:
            problems.append(f"no sent counts at all from {', '.join(silent)} (killed early?)")
    not_final = sorted(k for k, r in ours.items() if not r["final"])
    if not_final:
        problems.append(
            f"{len(not_final)} process(es) did not send final counts "
            f"(killed?): {', '.join(not_final)}"
        )
    for t in missing:
        problems.append(f"{t}: sent {topics[t]['sent']}, recorded {topics[t]['recorded']}")
    for t in extra:
        problems.append(
            f"{t}: recorded {topics[t]['recorded']}, more than the "
            f"{topics[t]['sent']} reported sent (a publisher that does not report?)"
        )
    return {
        "path": str(path),
        "truncated": truncated,
        "recorder": recorder,
        "lost": lost,
        "run_id": run_id,
        "reporters": len(ours),
        "final_reporters": len(ours) - len(not_final),
        "foreign_reporters": foreign,
        "topics": topics,
        "missing": missing,
        "extra": extra,
        "rpc": rpc,
        "problems": problems,
        "counts": counts,
    }


def summary_line(result: dict[str, Any]) -> str:
    """One line: 'complete: ...' or the first problem and how many more."""
    checked = sum(1 for t in result["topics"].values() if not t["early"])
    if not result["problems"]:
        return (
            f"complete: 0 lost, sent == recorded on {checked} topic(s) from "
            f"{result['reporters']} process(es)"
        )
    more = len(result["problems"]) - 1
    return f"NOT PROVEN COMPLETE: {result['problems'][0]}" + (f" (+{more} more)" if more else "")


__all__ = [
    "BagError",
    "RECORDER_METADATA",
    "check",
    "recorder_metadata",
    "summary_line",
]
