"""Nothing open that should not be, and the graph across hosts.

1. A default `cst-ros launch` listens on loopback only: every socket of the launch and of
   each process it starts is sampled with ``ss`` while the run goes on; each must be bound
   to 127.0.0.1 (or ::1), or be the DDS discovery multicast group (joined on ``lo`` only,
   see cst_ros/ros/network.py).  The control: a node started with ``--network subnet``
   does bind to a non-loopback address, so the sampling can see one.
2. The same run on three hosts: Linux network namespaces on one bridge
   (test/netns_helpers.py).  The simulators run on one host, the mapper and the transfer
   node on a second, the four FVI nodes with the recorder and the lead `cst-ros launch` on
   a third; the other two hosts run `cst-ros launch --join`.  Discovery is Fast DDS's
   default multicast (239.255.0.1) over the bridge with `--network subnet`.  The run must
   give the one-host run's (1.) chi, pi_tr, Psi and rewards bit for bit and a bag proven
   complete; with the models host's link down for 5 s in the middle it must still
   complete with the same numbers, or fail within 10 s with one line.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from common_helpers import watch_sockets
from netns_helpers import Hosts, cannot_make_namespaces

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
from cst_ros.ros.supervisor import LineBuffer, Supervisor  # noqa: E402

if shutil.which("ss") is None:
    pytest.skip("`ss` (iproute2) is not installed", allow_module_level=True)

ROOT = Path(__file__).resolve().parents[1]


def _on_loopback(address):
    host = address.rsplit(":", 1)[0].strip("[]")
    return host.startswith("127.") or host == "::1" or host.startswith("239.")


@pytest.fixture(scope="module")
def one_host(small_recorded_run):
    """The one-host reference: conftest's recorded default launch (loopback)."""
    return small_recorded_run


@pytest.fixture(scope="module")
def experiment(small_recorded_run):
    """The parameter file of every run here (mass-spring, small enough for a test)."""
    return small_recorded_run["params"]


def test_a_default_launch_binds_every_socket_to_loopback(one_host):
    assert one_host["seen"] is not None, "the shared run was not sampled (no `ss`?)"
    assert "network loopback" in one_host["out"], one_host["out"][:500]
    # the launch itself, 8 nodes and the recorder had sockets while it ran
    seen = one_host["seen"]
    assert len(seen) >= 10, seen
    outside = {pid: sorted(a for a in addrs if not _on_loopback(a)) for pid, addrs in seen.items()}
    assert not any(outside.values()), outside


def test_the_subnet_network_does_open_other_interfaces(tmp_path):
    # the control: the same sampling sees a non-loopback socket when one is asked for
    proc = subprocess.Popen(
        [sys.executable, "-m", "cst_ros.cli", "run", "--network", "subnet", "simulator_node"]
        + ["--ros-args", "-p", "role:=source", "-p", "live:=false"],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        seen = watch_sockets(
            proc,
            60,
            until=lambda s: any(not _on_loopback(a) for addrs in s.values() for a in addrs),
        )
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
    assert any(not _on_loopback(a) for addrs in seen.values() for a in addrs), seen


# -- several hosts ----------------------------------------------------------------------
_WHY_NOT = cannot_make_namespaces()
needs_namespaces = pytest.mark.skipif(
    _WHY_NOT is not None, reason=f"no network namespaces: {_WHY_NOT}"
)

PARTS = {"learners": "learners", "simulators": "simulators", "models": "models"}  # host: --nodes
# what a run computes: the latched chi, pi_tr and every Psi, compared as recorded bytes
COMPUTED = [
    "/chi",
    "/pi_tr",
    "/source/fvi/psi",
    "/target/fvi_transfer/psi",
    "/target/fvi_no_transfer/psi",
    "/target/fvi_uniform/psi",
]
ERROR = re.compile(r"^cst-ros launch: error: (.+)$")


def launch(experiment, *args):
    # --verbose: the tests read the nodes' lines (started pids, errors) of every host
    return [sys.executable, "-m", "cst_ros.cli", "launch", experiment, "--verbose", *args]


def numbers(run_json):
    """Results and diagnostics of a run without its timings and run id."""
    with open(run_json) as f:
        data = json.load(f)
    return {
        (section, key, field): value
        for section in ("results", "diagnostics")
        for key, fields in data[section].items()
        for field, value in fields.items()
        if "seconds" not in field and field != "run_id"
    }


def computed(bag):
    """topic -> the bytes of its last recorded message, for :data:`COMPUTED`."""
    from cst_ros.bag.reader import iter_raw

    last = {}
    for m in iter_raw(bag, topics=COMPUTED):
        last[m.topic] = bytes(m.data)
    return last


class TimedLines:
    """A process's output lines with the time each arrived."""

    def __init__(self):
        self.lines = []
        self.event = threading.Event()

    def __call__(self, line):
        self.lines.append((time.monotonic(), line))
        self.event.set()

    def first(self, pattern):
        rx = re.compile(pattern)
        return next(((t, ln) for t, ln in self.lines if rx.search(ln)), None)

    def text(self):
        return "\n".join(ln for _, ln in self.lines)


def run_on_hosts(hosts, experiment, workdir, name, during=None, timeout=180.0):
    """One recorded run on the three hosts; a dict of what it did (rc None: still running
    after ``timeout`` s, then stopped)."""
    with Supervisor(output=open(os.devnull, "w")) as sup:
        common = ["--domain-id", str(sup.domain_id), "--network", "subnet", "--wait", "90"]
        out = {host: TimedLines() for host in PARTS}
        for host, nodes in PARTS.items():
            part = (
                ["--name", name, "--json", f"{name}.json", "--nodes", nodes]
                if host == "learners"  # the lead
                else ["--join", "--nodes", nodes]
            )
            sup.start(
                host,
                hosts.prefix(host) + launch(experiment, *part, *common),
                cwd=workdir,
                output=LineBuffer(out[host]),
            )
        if during is not None:
            during(out)
        deadline = time.monotonic() + timeout
        for proc in sup.processes.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(max(0.1, deadline - time.monotonic()))
        rcs = {host: p.poll() for host, p in sup.processes.items()}
    return {
        "rc": rcs,
        "out": out,
        "json": os.path.join(workdir, f"{name}.json"),
        "bag": os.path.join(workdir, "runs", name, f"{name}.mcap"),
    }


@pytest.fixture(scope="module")
def hosts():
    with Hosts(list(PARTS)) as h:
        yield h


def assert_same_numbers(r, reference):
    assert numbers(r["json"]) == numbers(reference["json"])
    mine, theirs = computed(r["bag"]), computed(reference["bag"])
    assert sorted(mine) == sorted(COMPUTED), sorted(mine)
    assert mine == theirs, [t for t in COMPUTED if mine.get(t) != theirs.get(t)]


def assert_bag_complete(r):
    from cst_ros.bag.counts import check

    result = check(r["bag"])
    assert not result["problems"], result["problems"]
    # every node of the graph, the lead's monitor and both joined launches reported
    assert result["reporters"] == 11, result["reporters"]


@needs_namespaces
def test_the_graph_on_three_hosts_equals_the_one_host_run_bit_for_bit(
    hosts, experiment, one_host, tmp_path
):
    before = {h: hosts.traffic(h) for h in PARTS}
    r = run_on_hosts(hosts, experiment, str(tmp_path), "three_hosts")
    for host in PARTS:
        text = r["out"][host].text()
        said = [ln for ln in text.splitlines() if "error" in ln.lower() or "bag check" in ln]
        assert r["rc"][host] == 0, (host, said[-20:], text[-3000:])
    assert "the lead finished the run" in r["out"]["models"].text()
    assert_same_numbers(r, one_host)
    assert_bag_complete(r)
    # the messages went over the links (the nodes are in three namespaces, no shared
    # memory between them), and nothing could leave the bridge: one on-link route each
    for host in PARTS:
        assert hosts.traffic(host) - before[host] > 100_000, host
        assert hosts.routes(host) == [
            f"{hosts.address(host).rsplit('.', 1)[0]}.0/24 dev eth0 proto kernel scope link "
            f"src {hosts.address(host)}"
        ], hosts.routes(host)


@needs_namespaces
def test_the_models_host_away_for_5_s_mid_run_completes_or_fails_fast(
    hosts, experiment, one_host, tmp_path
):
    cut = {}

    def during(out):
        # mid-run: pi_tr is built on the models host, the target FVI arms start to query it
        deadline = time.monotonic() + 150
        while out["models"].first(r"\[transfer\].*pi_tr ready") is None:
            assert time.monotonic() < deadline, out["models"].text()[-3000:]
            out["models"].event.wait(0.5)
            out["models"].event.clear()
        hosts.link("models", up=False)
        cut["down"] = time.monotonic()
        time.sleep(5.0)
        hosts.link("models", up=True)
        cut["up"] = time.monotonic()

    r = run_on_hosts(hosts, experiment, str(tmp_path), "link_down", during=during)
    assert "down" in cut and "up" in cut
    ended = r["out"]["learners"].lines[-1][0]
    print(f"link down for {cut['up'] - cut['down']:.1f} s; rc {r['rc']}; the lead ended "
          f"{ended - cut['up']:.1f} s after the link came back")  # fmt: skip
    if all(rc == 0 for rc in r["rc"].values()):
        assert_same_numbers(r, one_host)
        assert_bag_complete(r)
    else:
        # failed: the lead says why in one line, within 10 s of the cut
        err = r["out"]["learners"].first(ERROR.pattern)
        assert err is not None, r["out"]["learners"].text()[-3000:]
        assert r["rc"]["learners"] == 1
        assert err[0] - cut["down"] < 10.0, (err, cut, r["out"]["learners"].text()[-3000:])
        assert "Traceback" not in r["out"]["learners"].text()


@needs_namespaces
def test_a_node_killed_on_a_joined_host_ends_every_launch_with_one_line(
    hosts, experiment, tmp_path
):
    killed = {}

    def during(out):
        deadline = time.monotonic() + 120
        # mid-run: chi is learned, pi_tr is being built and the source FVI runs
        while (m := out["models"].first(r"\[mapper\] started pid (\d+)")) is None or out[
            "models"
        ].first(r"\[mapper\].*chi learned") is None:
            assert time.monotonic() < deadline, out["models"].text()[-3000:]
            out["models"].event.wait(0.5)
            out["models"].event.clear()
        pid = int(re.search(r"started pid (\d+)", m[1]).group(1))
        os.kill(pid, signal.SIGKILL)
        killed.update(pid=pid, at=time.monotonic())

    r = run_on_hosts(hosts, experiment, str(tmp_path), "kill", during=during)
    assert killed, "the mapper never started"
    assert r["rc"] == {"learners": 1, "simulators": 1, "models": 1}, r["rc"]
    says = rf"mapper \(pid {killed['pid']}\) was killed by SIGKILL during the run"
    for host, expected in (
        ("models", rf"^{says}$"),
        ("learners", rf"^/_cst_launch_join_\w+ \(running mapper, transfer\) failed: {says}"),
        ("simulators", rf"^the lead ended the run: /_cst_launch_join_\w+ .*{says}"),
    ):
        errors = [(t, m.group(1)) for t, ln in r["out"][host].lines if (m := ERROR.match(ln))]
        assert len(errors) == 1 and re.search(expected, errors[0][1]), (host, errors)
        assert errors[0][0] - killed["at"] < 10.0, (host, errors[0][0] - killed["at"])
        assert "Traceback" not in r["out"][host].text(), host
