"""A run recorded by `cst-ros launch`, read back and evaluated offline, then replayed.

* every message of every topic decodes with mcap_ros2 (independent of our writer);
* `cst-ros bag evaluate` rebuilds chi, pi1*, pi_tr and both Psi exactly, and says so;
  changed parameters are a mismatch (exit 1); bad files a clear error, no traceback;
* the recorded transitions replayed into fresh nodes (simulators not publishing any)
  reproduce the recorded chi and every Psi within 1e-9;
* every Python snippet of the docs that reads a bag (the stock mcap_ros2 and rosbags
  readers of msg_docs/bags.md among them) runs as written on the recorded bag.
"""

import json
import os
import re
import subprocess
import sys
import textwrap
import threading
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from bag_helpers.fixtures import decode_all  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from cst_ros import bag_evaluate  # noqa: E402
from cst_ros.core.config import load_parameters  # noqa: E402
from cst_ros.launch.graph import GRAPH, node_command  # noqa: E402
from cst_ros.ros.background import BackgroundNode  # noqa: E402
from cst_ros.ros.messages import latched_qos  # noqa: E402
from cst_ros.ros.supervisor import Supervisor, pick_domain_id  # noqa: E402

CLI = [sys.executable, "-m", "cst_ros.cli"]
PSI_TOPICS = list(bag_evaluate.PSI.values())


def small_params(**fvi):
    p = load_parameters("mass_spring")
    p["source"]["fvi_samples"] = 600
    p["evaluation"]["n_starts"] = 100
    p["fvi"]["max_outer"] = 6
    p["fvi"].update(fvi)
    p["seed"], p["samples"] = 5, 400
    return p


def write_params(path, params):
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    return str(path)


@pytest.fixture(scope="module")
def run_dir(small_recorded_run):
    # conftest's recorded launch of these parameters (shared with test_network.py)
    d = small_recorded_run["dir"]
    assert yaml.safe_load((d / "small.yaml").read_text())["/**"]["ros__parameters"] == (
        small_params()
    )
    assert (d / "runs" / "rec" / "rec.mcap").is_file()
    return d


def test_the_launch_shows_its_progress_and_keeps_the_nodes_logs_in_the_run_folder(
    small_recorded_run,
):
    # the shared run is a default (neither --verbose nor --quiet) launch
    out, d = small_recorded_run["out"], small_recorded_run["dir"]
    lines = out.splitlines()
    assert not [ln for ln in lines if "[INFO]" in ln], out[:3000]  # no node's routine line
    for stage in ("recording to runs/rec/rec.mcap", "started 9 node processes", "the run starts"):
        assert any(stage in ln for ln in lines), (stage, out[:3000])  # 9: with the controller
    assert any(ln.startswith("chi (Algorithm 2) learned: matched fraction") for ln in lines)
    assert any(ln.startswith("pi_tr (Algorithm 3) built: accepted fraction") for ln in lines)
    for arm in ("source", "transfer", "no_transfer", "uniform"):
        assert any(ln.split()[:3] == [arm, "round", "1:"] for ln in lines), (arm, out[:3000])
        assert any(ln.split() == [arm, "done"] for ln in lines), (arm, out[:3000])
    logs = d / "runs" / "rec" / "logs"
    mapper = (logs / "mapper.log").read_text()
    assert "[mapper] started pid" in mapper and "[mapper] [INFO]" in mapper
    assert "chi learned" in mapper and "[mapper] exited with code 0" in mapper
    every = (logs / "launch.log").read_text()
    assert "[fvi_transfer] [INFO]" in every and "transfer     round 1:" in every


def bag_of(run_dir):
    return str(run_dir / "runs" / "rec" / "rec.mcap")


def test_every_message_of_every_topic_decodes_with_mcap_ros2(run_dir):
    decoded = decode_all(bag_of(run_dir))
    for topic in [
        "/cst_ros/experiment",
        "/chi",
        "/pi_tr",
        "/source/transitions",
        "/target/transitions",
        "/source/task_description",
        "/rosout",
        "/diagnostics",
        "/chi/diagnostics",
        "/pi_tr/request",
        "/pi_tr/reply",
        "/source/fvi/run/_service_event",
    ] + PSI_TOPICS:
        assert decoded.get(topic), f"{topic} missing or empty"
    # the volatile RPC traffic is complete: the launch starts the work only once the
    # recorder is subscribed, so every request and every reply is in the bag
    for prefix in ("/source/model", "/target/model", "/pi_tr"):
        assert len(decoded[prefix + "/request"]) == len(decoded[prefix + "/reply"]) > 0, prefix
    assert len(decoded["/source/fvi/run/_service_event"]) == 2  # request and response
    result = json.loads((run_dir / "result.json").read_text())["results"]
    _, psi = decoded["/target/fvi_transfer/psi"][-1]
    np.testing.assert_array_equal(np.asarray(psi.data), result["transfer"]["psi_alg4"])
    # every batch of the latched transition topic, as the simulator published it
    n = small_params()["samples"]
    rows = sum(m.layout.dim[0].size for _, m in decoded["/target/transitions"])
    assert rows == n


ROOT = Path(__file__).resolve().parents[1]
DEMO_BAG = "runs/demo/demo.mcap"  # the bag the docs' snippets read


def _bag_snippets():
    """(page:index, code) of every ```python block of the docs that reads DEMO_BAG."""
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    pages += sorted((ROOT / "msg_docs").glob("*.md"))
    out = []
    for page in pages:
        blocks = re.findall(r"^( *)```python\n(.*?)^\1```", page.read_text(), re.M | re.S)
        for i, (_, code) in enumerate(blocks):
            if DEMO_BAG in code:
                out.append((f"{page.relative_to(ROOT)}:{i}", textwrap.dedent(code)))
    return out


SNIPPETS = _bag_snippets()


def test_the_docs_show_both_stock_readers():
    code = "".join(c for _, c in SNIPPETS)
    assert "rosbags.highlevel" in code and "mcap_ros2" in code, [n for n, _ in SNIPPETS]


@pytest.mark.parametrize("code", [c for _, c in SNIPPETS], ids=[n for n, _ in SNIPPETS])
def test_every_bag_snippet_of_the_docs_runs_on_a_recorded_bag(run_dir, tmp_path, code):
    from cst_ros.bag.reader import bag_info

    bag = bag_of(run_dir)
    proc = subprocess.run(
        [sys.executable, "-c", code.replace(DEMO_BAG, bag)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert lines
    if all(ln.startswith("/") for ln in lines):  # a reader: one line per decoded message
        counts = Counter(ln.split()[0] for ln in lines)
        assert counts == {t["name"]: t["count"] for t in bag_info(bag)["topics"] if t["count"]}
        assert counts["/source/fvi/run/_service_event"] == 2  # the service events too
    else:  # the run's samples, from each /cst_ros/experiment message (latched, then gated)
        assert set(lines) == {str(small_params()["samples"])}


def test_bag_evaluate_reproduces_every_recorded_model(run_dir, tmp_path):
    out = tmp_path / "eval.json"
    proc = subprocess.run(
        CLI + ["bag", "evaluate", bag_of(run_dir), "--json", str(out), "--fresh-starts", "200"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())
    assert report["mismatches"] == []
    drives = {
        f"drive {leg['policy'].removeprefix('fvi:/target/')}" for leg in report["closed_loop"]
    }
    assert len(drives) == 2 and "drive pi_tr" in drives  # the run's --drive: its two legs
    assert (
        set(report["checks"])
        == {
            "chi training set",
            "pi1* Psi",
            "pi_tr pairs",
            "transfer Psi",
            "no_transfer Psi",
            "uniform Psi",
        }
        | drives
    )
    assert all(d is not None and d <= 1e-9 for d in report["checks"].values())
    assert set(report["fresh_evaluation"]) == {"transfer", "no_transfer", "uniform"}
    for r in report["fresh_evaluation"].values():
        assert r["alg4_stop_reason"] in ("psi", "policy", "fixed_point", "cycle", "max_outer")
    assert "OK: every recorded model is reproduced" in proc.stdout
    assert "recording: complete: 0 lost" in proc.stdout and report["recording"]["complete"]


def test_bag_evaluate_learns_the_target_from_the_bag_alone(run_dir, tmp_path):
    # the run planned on the simulator: the learned arms are evaluated, not compared
    out = tmp_path / "learned.json"
    proc = subprocess.run(
        CLI
        + ["bag", "evaluate", bag_of(run_dir), "--model", "learned", "--json", str(out)]
        + ["--fresh-starts", "100"],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())
    assert report["mismatches"] == []
    # the drive is checked against the recorded policies, whatever the arms are rebuilt on
    assert set(report["checks"]) - {c for c in report["checks"] if c.startswith("drive ")} == {
        "chi training set",
        "pi1* Psi",
        "pi_tr pairs",
    }
    assert len(report["not_compared"]) == 3
    assert report["models"]["recorded"] == dict.fromkeys(report["models"]["rebuilt"], "simulator")
    assert set(report["models"]["rebuilt"].values()) == {"learned"}
    assert report["model_diagnostics"]["n_transitions"] == report["samples"]
    for r in report["fresh_evaluation"].values():
        assert -10.0 <= r["learned_score"] <= 10.0
    assert "learned from the bag" in proc.stdout and "not compared" in proc.stdout


def test_every_sent_message_is_in_the_bag(run_dir):
    from cst_ros.bag.counts import check

    result = check(bag_of(run_dir))
    assert result["problems"] == [] and result["lost"] == 0
    assert (
        result["reporters"] == result["final_reporters"] == len(GRAPH) + 2
    )  # + the controller (--drive), the monitor
    for topic in (
        "/source/model/request",
        "/source/model/reply",
        "/target/model/request",
        "/pi_tr/reply",
        "/source/fvi/progress",
        "/source/fvi/result",
        "/chi",
    ):
        row = result["topics"][topic]
        assert row["sent"] == row["recorded"] > 0 and not row["early"], (topic, row)
    assert all(req == rep for req, rep in result["rpc"].values()), result["rpc"]
    proc = subprocess.run(
        CLI + ["bag", "check", bag_of(run_dir)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and "complete: 0 lost" in proc.stdout, proc.stdout
    info = subprocess.run(
        CLI + ["bag", "info", bag_of(run_dir)], capture_output=True, text=True, timeout=60
    )
    assert re.search(r"^Recorder: +(\d+) received, \1 written, 0 lost$", info.stdout, re.M), (
        info.stdout[-500:]
    )


def test_bag_evaluate_fails_on_an_unproven_recording_unless_allow_loss(run_dir, tmp_path):
    # a bag cut just before the recorder's closing record, then recovered: every message
    # is there, but nothing says how many the recorder lost
    data = open(bag_of(run_dir), "rb").read()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: data.index(b"cst_ros_recorder") - 13])  # opcode, length, name length
    fixed = tmp_path / "fixed.mcap"
    subprocess.run(
        CLI + ["bag", "recover", str(cut), str(fixed)], check=True, capture_output=True, timeout=60
    )
    base = CLI + ["bag", "evaluate", str(fixed), "--fresh-starts", "20"]
    strict = subprocess.run(base, capture_output=True, text=True, timeout=120)
    assert strict.returncode == 1 and "OK: every recorded model" in strict.stdout
    assert "NOT PROVEN COMPLETE: no cst_ros_recorder metadata" in strict.stdout
    lenient = subprocess.run(base + ["--allow-loss"], capture_output=True, text=True, timeout=120)
    assert lenient.returncode == 0 and "(accepted: --allow-loss)" in lenient.stdout


def test_bag_evaluate_reports_a_mismatch_when_the_parameters_differ(run_dir, tmp_path):
    other = small_params()
    other["mapping"]["beta1"] = 0.3  # another chi than the one recorded
    cfg = write_params(tmp_path / "other.yaml", other)
    proc = subprocess.run(
        CLI + ["bag", "evaluate", bag_of(run_dir), "--params", cfg, "--fresh-starts", "50"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1
    assert "MISMATCH" in proc.stdout and "chi training set" in proc.stdout


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", "empty"),
        (b"this is not an mcap file at all" * 10, "MCAP"),
    ],
)
def test_bag_evaluate_and_info_explain_bad_files(tmp_path, content, message):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    for cmd in (["bag", "evaluate", str(bad)], ["bag", "info", str(bad)]):
        proc = subprocess.run(CLI + cmd, capture_output=True, text=True, timeout=60)
        assert proc.returncode != 0
        assert message.lower() in proc.stderr.lower() and "Traceback" not in proc.stderr


def test_bag_evaluate_explains_a_truncated_bag(run_dir, tmp_path):
    data = open(bag_of(run_dir), "rb").read()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    proc = subprocess.run(
        CLI + ["bag", "evaluate", str(cut)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "truncated" in proc.stderr.lower() and "recover" in proc.stderr.lower()


def test_a_bag_without_the_run_parameters_needs_them(tmp_path):
    from cst_ros.bag.writer import BagWriter

    path = tmp_path / "plain.mcap"
    with BagWriter(path):
        pass
    proc = subprocess.run(
        CLI + ["bag", "evaluate", str(path)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 1 and "/cst_ros/experiment" in proc.stderr
    assert proc.stderr.startswith("cst-ros bag evaluate: error: ")


class _Latest:
    """Latched Float64MultiArray topics of a domain, last message each."""

    def __init__(self, domain_id, topics):
        self.background = BackgroundNode("_test_replay_probe", domain_id=domain_id)
        self.msgs, self.cv = {}, threading.Condition()
        for t in topics:
            self.background.node.create_subscription(
                Float64MultiArray, t, lambda m, t=t: self._on(t, m), latched_qos()
            )

    def _on(self, topic, msg):
        with self.cv:
            self.msgs[topic] = msg
            self.cv.notify_all()

    def wait_all(self, topics, timeout):
        with self.cv:
            return self.cv.wait_for(lambda: all(t in self.msgs for t in topics), timeout)

    def close(self):
        self.background.close()


def test_replaying_the_transitions_into_fresh_nodes_reproduces_chi_and_psi(run_dir):
    recorded, _ = bag_evaluate.read_run(bag_of(run_dir))
    cfg = write_params(run_dir / "replay.yaml", small_params())
    supervisor = Supervisor(domain_id=pick_domain_id(), output=open(os.devnull, "w"))
    probe = _Latest(supervisor.domain_id, ["/chi"] + PSI_TOPICS)
    try:
        for name, module, ns, node, extra in GRAPH:
            if module == "simulator_node":  # models only: the transitions come from the bag
                extra = {**extra, "publish_transitions": False}
            supervisor.start(name, node_command(module, ns, node, cfg, extra))
        supervisor.start(
            "player",
            CLI
            + [
                "bag",
                "play",
                bag_of(run_dir),
                "--topics",
                "/source/transitions",
                "/target/transitions",
                "--wait-for-subscribers",
                "30",
            ],
        )
        assert probe.wait_all(["/chi"] + PSI_TOPICS, 180), f"have {sorted(probe.msgs)}"
        for topic in ["/chi"] + PSI_TOPICS:
            fresh = np.asarray(probe.msgs[topic].data)
            want = np.asarray(recorded[topic].data)
            assert fresh.shape == want.shape, topic
            np.testing.assert_allclose(fresh, want, rtol=0, atol=1e-9, err_msg=topic)
    finally:
        probe.close()
        supervisor.stop()
        supervisor.close()
