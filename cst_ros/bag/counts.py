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
        if key in ("lost_by_topic", "subscribed_ns", "matched_ns", "publishers"):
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
            values, clients = {}, {}
            for kv in status.values:
                if kv.key.startswith("clients "):
                    clients[kv.key[len("clients ") :]] = set(kv.value.split())
                elif not kv.key.startswith("matched "):
                    values[kv.key] = kv.value
            last[key] = {
                "final": status.message == "final",
                "run_id": values.pop("run_id", ""),
                "topics": {t: tuple(int(x) for x in v.split()) for t, v in values.items()},
                "clients": clients,
            }
    return last


def _request_ids(path, topics, allow_truncated) -> dict[str, list[str]]:
    """topic -> the request id of every message on it ('' where it has none)."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    from cst_ros.ros.rpc import REQUEST_ID_PREFIX

    out: dict[str, list[str]] = {t: [] for t in topics}
    for m in iter_raw(path, topics=list(topics), allow_truncated=allow_truncated):
        try:
            dims = deserialize_message(m.data, Float64MultiArray).layout.dim
        except Exception:  # noqa: BLE001 - not a batch at all: nobody's request
            dims = []
        rid = next((d.label for d in dims if d.label.startswith(REQUEST_ID_PREFIX)), "")
        out[m.topic].append(rid)
    return out


def _client(request_id: str) -> str:
    # request_id:<uuid>:<seq> -> <uuid>
    parts = request_id.split(":")
    return parts[1] if len(parts) == 3 else ""


def _foreign_requests(path, counts, ours, allow_truncated) -> dict[str, dict[str, int]]:
    """Per RPC request topic, the requests of clients this run did not report.

    Every cst_ros process reports its RPC clients' uuids (``clients <topic>``); a request
    whose uuid is not among them came from outside the run: recorded, but not part of
    what the run's processes sent.  Its replies are the run's (the server sent them).  A
    foreign request can reach the server before the recorder has matched its new client
    (volatile QoS): then only the reply is in the bag, counted as ``unrecorded``."""
    topics = [t for t in counts if t.endswith("/request")]
    mine: dict[str, set] = {}
    for r in ours.values():
        for topic, uuids in r["clients"].items():
            mine.setdefault(topic, set()).update(uuids)
    topics = [t for t in topics if t in mine]  # an old bag without client ids: no split
    if not topics:
        return {}
    replies = {t: t[: -len("request")] + "reply" for t in topics}
    ids = _request_ids(
        path, topics + [r for r in replies.values() if r in counts], allow_truncated
    )
    out = {}
    for topic in topics:
        foreign = [rid for rid in ids[topic] if _client(rid) not in mine[topic]]
        answered = {
            rid for rid in ids.get(replies[topic], []) if rid and _client(rid) not in mine[topic]
        }
        unrecorded = len(answered - set(foreign))
        if foreign or unrecorded:
            out[topic] = {
                "messages": len(foreign),
                "clients": len({_client(rid) for rid in foreign} | {_client(r) for r in answered}),
                "unrecorded": unrecorded,
            }
    return out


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
        ``foreign_reporters`` (reports of another run id), ``foreign`` (request topic ->
        ``{messages, clients, unrecorded}``: requests of RPC clients outside the run, not
        counted against what the run sent; see :func:`_foreign_requests`), ``topics`` (topic ->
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
    foreign_reporters = sorted(k for k in reports if k not in ours)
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
    foreign = _foreign_requests(path, counts, ours, truncated)
    topics, missing, extra = {}, [], []
    for topic, (n, first) in sorted(sent.items()):
        recorded = counts.get(topic, 0) - foreign.get(topic, {}).get("messages", 0)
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
    run_nodes = {k.split(" (")[0] for k in ours}
    for t in extra:
        outside = [
            n
            for n in (recorder or {}).get("publishers", {}).get(t, [])
            if n not in run_nodes and not n.startswith("/_cst_rpc_")
        ]
        who = (
            f"publisher(s) not of this run: {', '.join(outside)}"
            if outside
            else "a publisher that does not report?"
        )
        problems.append(
            f"{t}: recorded {topics[t]['recorded']}, more than the "
            f"{topics[t]['sent']} reported sent ({who})"
        )
    return {
        "path": str(path),
        "truncated": truncated,
        "recorder": recorder,
        "lost": lost,
        "run_id": run_id,
        "reporters": len(ours),
        "final_reporters": len(ours) - len(not_final),
        "foreign_reporters": foreign_reporters,
        "foreign": foreign,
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
            f"{result['reporters']} process(es)" + foreign_text(result)
        )
    more = len(result["problems"]) - 1
    return f"NOT PROVEN COMPLETE: {result['problems'][0]}" + (f" (+{more} more)" if more else "")


def foreign_text(result: dict[str, Any]) -> str:
    """'; foreign traffic: ...' for the requests of clients outside the run, or ''."""
    foreign = result.get("foreign") or {}
    if not foreign:
        return ""
    parts = []
    for topic, f in sorted(foreign.items()):
        text = f"{f['messages']} message(s) from {f['clients']} client(s) on {topic}"
        if f["unrecorded"]:
            text += f" (+{f['unrecorded']} answered but not recorded)"
        parts.append(text)
    return "; foreign traffic, not of this run: " + ", ".join(parts)


__all__ = [
    "BagError",
    "foreign_text",
    "RECORDER_METADATA",
    "check",
    "recorder_metadata",
    "summary_line",
]
