"""Nothing open that should not be: a default `cst-ros launch` listens on loopback only.

Every socket of the launch and of each process it starts is sampled with ``ss`` while the
run goes on; each must be bound to 127.0.0.1 (or ::1), or be the DDS discovery multicast
group (joined on ``lo`` only, see cst_ros/ros/network.py).  The control: a node started with
``--network subnet`` does bind to a non-loopback address, so the sampling can see one.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
if shutil.which("ss") is None:
    pytest.skip("`ss` (iproute2) is not installed", allow_module_level=True)

ROOT = Path(__file__).resolve().parents[1]
_PID = re.compile(r"pid=(\d+),")


def _family_tree(pid):
    """``pid`` and its descendants."""
    out, todo = {pid}, [pid]
    while todo:
        p = todo.pop()
        try:
            children = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        for c in map(int, children):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _sockets(pids):
    """{pid: {local address:port}} of every TCP/UDP socket (any state) of ``pids``."""
    text = subprocess.run(
        ["ss", "-H", "-uatnp"], capture_output=True, text=True, timeout=10
    ).stdout
    found = {}
    for line in text.splitlines():
        fields = line.split()
        if len(fields) < 6:
            continue
        for pid in map(int, _PID.findall(line)):
            if pid in pids:
                found.setdefault(pid, set()).add(fields[4])
    return found


def _on_loopback(address):
    host = address.rsplit(":", 1)[0].strip("[]")
    return host.startswith("127.") or host == "::1" or host.startswith("239.")


def _watch(proc, seconds, until=None):
    seen = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and proc.poll() is None:
        for pid, addrs in _sockets(_family_tree(proc.pid)).items():
            seen.setdefault(pid, set()).update(addrs)
        if until is not None and until(seen):
            break
        time.sleep(0.2)
    return seen


def test_a_default_launch_binds_every_socket_to_loopback(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "CST_ROS_NETWORK"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cst_ros.cli", "launch", "pendulum_cartpole", "--samples", "200"]
        + ["--quiet", "--name", "net"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        seen = _watch(proc, 240)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out[-3000:]
    assert "network loopback" in out, out[:500]
    # the launch itself, 8 nodes and the recorder had sockets while it ran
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
        seen = _watch(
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
