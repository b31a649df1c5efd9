"""The shipped launch file under the real `ros2 launch` ($CST_ROS2CLI_VENV, docs/ros2.md).

The package is built into a wheel and installed (non-editable) into a temporary prefix, as
ros2-facts describes: `ros2 launch` finds `share/cst_ros/launch/` and the `lib/cst_ros/`
shims through AMENT_PREFIX_PATH; the shims exec the console scripts, whose interpreter is
this test's venv (rclpy, numpy, scipy), while the launch file itself runs in ros2cli's Python.
Both experiments run until both target results are published, then the launch is stopped
with SIGINT to its process group, as a terminal's Ctrl-C does.
"""

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time

import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from common_helpers import pip_install_prefix, ros2cli_venv  # noqa: E402

from cst_ros.launch.graph import GRAPH  # noqa: E402
from cst_ros.ros.supervisor import LineBuffer, Supervisor, pick_domain_id, process_alive  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = (
    "/target/fvi_transfer/result",
    "/target/fvi_no_transfer/result",
    "/target/fvi_uniform/result",
)


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(ros2cli venv, install prefix, scratch dir) with cst_ros installed into the prefix."""
    venv = str(ros2cli_venv())
    work = tmp_path_factory.mktemp("ros2_launch")
    src = work / "src"
    files = (
        subprocess.run(["git", "-C", ROOT, "ls-files", "-z"], capture_output=True, check=True)
        .stdout.decode()
        .split("\0")
    )
    for rel in filter(None, files):  # the working tree's versions of the tracked files
        if os.path.isfile(os.path.join(ROOT, rel)):
            os.makedirs(os.path.dirname(src / rel), exist_ok=True)
            shutil.copy2(os.path.join(ROOT, rel), src / rel)
    # ros2cli's pip has `wheel` (bdist_wheel); installing the wheel with this venv's pip
    # gives console scripts that run this venv's Python
    subprocess.run(
        [
            os.path.join(venv, "bin", "pip"),
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(work / "wheel"),
            str(src),
        ],
        check=True,
        cwd=work,
    )
    wheel = next((work / "wheel").glob("cst_ros-*.whl"))
    installed = pip_install_prefix(wheel, work / "prefix", work)
    assert installed.returncode == 0, installed.stderr
    return venv, work / "prefix", work


class _Results:
    """Latched results of one domain, seen from this process."""

    def __init__(self, domain_id, topics=RESULTS):
        from std_msgs.msg import String

        from cst_ros.ros.background import BackgroundNode
        from cst_ros.ros.messages import latched_qos

        self.background = BackgroundNode("_test_ros2_launch_probe", domain_id=domain_id)
        self.results = {}
        self.topics = topics
        self.done = threading.Event()
        for topic in topics:
            self.background.node.create_subscription(
                String, topic, lambda m, t=topic: self._on(t, m), latched_qos()
            )

    def _on(self, topic, msg):
        self.results[topic] = json.loads(msg.data)
        if all(t in self.results for t in self.topics):
            self.done.set()

    def close(self):
        self.background.close()


def _ros2_launch(installed, label, domain, arguments):
    """(bash script, environment) of `ros2 launch cst_ros cst_ros.launch.py <arguments>`."""
    venv, prefix, work = installed
    site = prefix / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    scratch = work / f"tmp_{label}"
    scratch.mkdir()
    script = (
        f". {venv}/env.sh && export ROS_DOMAIN_ID={domain} ROS_HOME={scratch} "
        f"ROS_LOG_DIR={scratch}/log TMPDIR={scratch} && "
        f"exec ros2 launch cst_ros cst_ros.launch.py {arguments}"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ROS_", "AMENT_"))}
    env.update(AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(site), PYTHONUNBUFFERED="1")
    return script, env


@pytest.mark.parametrize(
    "arguments, needle",
    [
        ("experiment:=nonexistent", "experiment:=nonexistent: no such experiment file"),
        ("samples:=0", "exited with code 1"),  # every node refuses n = 0
    ],
)
def test_ros2_launch_says_when_it_failed_and_exits_non_zero(installed, arguments, needle):
    label = arguments.split(":=")[0]
    script, env = _ros2_launch(installed, label, pick_domain_id(), arguments)
    sup = Supervisor(env=env, discovery_range=None, output=LineBuffer(), sigint_timeout=30.0)
    try:
        rc, out = sup.run_to_end("ros2_launch", ["bash", "-c", script], timeout=120)
    finally:
        sup.close()
    assert rc == 1, out[-3000:]
    assert "Caught exception in launch" in out and needle in out, out[-3000:]
    if label == "experiment":  # refused before any node starts
        assert "process started with pid" not in out, out[-3000:]


# the cart-pole run also drives: drive_steps:= adds the controller, which drives after the
# arms, 10 steps per leg
@pytest.mark.parametrize("experiment, drive", [("mass_spring", 0), ("pendulum_cartpole", 10)])
def test_ros2_launch_runs_the_graph_and_stops_cleanly_on_sigint(installed, experiment, drive):
    domain = pick_domain_id()
    script, env = _ros2_launch(
        installed,
        experiment,
        domain,
        f"experiment:={experiment} samples:=200 run_id:=test-{experiment} drive_steps:={drive}",
    )
    drive_topic = "/target/controller/drive"
    probe = _Results(domain, RESULTS + ((drive_topic,) if drive else ()))
    lines = LineBuffer()
    # SIGINT to the process group: the terminal's Ctrl-C; ros2 launch gets 30 s to stop
    sup = Supervisor(env=env, discovery_range=None, output=lines, sigint_timeout=30.0)
    try:
        sup.start("ros2_launch", ["bash", "-c", script])
        finished = probe.done.wait(120)
        running = sup.returncodes()["ros2_launch"] is None
        rc = sup.stop()["ros2_launch"]
    finally:
        probe.close()
        sup.close()
    out = lines.text()
    assert finished and running, out[-3000:]
    pids = [int(p) for p in re.findall(r"process started with pid \[(\d+)\]", out)]
    assert len(pids) == len(GRAPH) + (1 if drive else 0), out[-3000:]
    if drive:
        d = probe.results[drive_topic]
        assert "error" not in d and d["run_id"] == f"test-{experiment}", d
        assert [leg["policy"] for leg in d["legs"]][0] == "pi_tr" and d["steps"] == 10, d
        assert d["legs"][0]["start"] == d["legs"][1]["start"], d  # one start for both legs
    for topic in RESULTS:
        r = probe.results[topic]
        assert "error" not in r and r["samples"] == 200 and r["run_id"] == f"test-{experiment}", r
    assert rc == 0, out[-3000:]
    deadline = time.monotonic() + 5
    while any(process_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [p for p in pids if process_alive(p)], "node processes left behind"
    assert "Traceback" not in out, out[-3000:]
    assert not re.search(r"process has died|exit code -?[1-9]", out), out[-3000:]
