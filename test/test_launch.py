"""`cst-ros launch` stops every node process on Ctrl-C: no orphans, exit code 130."""
import os
import re
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from cst_ros.launch import GRAPH  # noqa: E402
from cst_ros.ros.launcher import pick_domain_id  # noqa: E402


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purpose once its parent reaped it; check /proc state
    try:
        return open(f"/proc/{pid}/stat").read().split()[2] != "Z"
    except OSError:
        return False


def test_ctrl_c_stops_every_node_and_leaves_no_orphans():
    proc = subprocess.Popen([sys.executable, "-m", "cst_ros.cli", "launch", "mass_spring",
                             "--no-record", "--samples", "100000", "--domain-id",
                             str(pick_domain_id())],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    pids, lines = {}, []
    deadline = time.monotonic() + 120
    try:
        # every node started and the mapper collecting: the pipeline is busy
        for line in proc.stdout:
            lines.append(line)
            m = re.match(r"\[(\w+)\] started pid (\d+)", line)
            if m:
                pids[m.group(1)] = int(m.group(2))
            if len(pids) == len(GRAPH) and "[mapper]" in line and "waiting for" in line:
                break
            assert time.monotonic() < deadline, "".join(lines[-30:])
        assert len(pids) == len(GRAPH), "".join(lines[-30:])
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, rest[-2000:]
    assert "interrupted" in rest
    gone_by = time.monotonic() + 10
    while any(_alive(p) for p in pids.values()) and time.monotonic() < gone_by:
        time.sleep(0.1)
    assert not [n for n, p in pids.items() if _alive(p)], "node processes left behind"
