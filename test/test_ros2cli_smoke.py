"""The package under the real ROS 2 command line: `ros2 run`, `ros2 topic echo`, `ros2 param set`.

Needs the real ROS 2 CLI's venv named by ``$CST_ROS2CLI_VENV`` (docs/ros2.md; `.ci/run`
makes one and sets it); skipped otherwise. The package
is installed with a plain (non-editable) ``pip install`` into a temporary prefix, which is
what `ros2 run` finds through AMENT_PREFIX_PATH: the ament index entry and the per-node shims in
``<prefix>/lib/cst_ros/`` (see setup.py). The node runs on this test run's ROS_DOMAIN_ID.
"""

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from common_helpers import pip_install_prefix, ros2cli_env, ros2cli_venv

from cst_ros.ros.supervisor import LineBuffer, Supervisor

REPO = Path(__file__).resolve().parents[1]
VENV = Path()  # the ros2cli venv, set by _venv (a skip where there is none)


@pytest.fixture(scope="module", autouse=True)
def _venv():
    global VENV
    VENV = ros2cli_venv()


def ros2_env(prefix, tmp):
    """The environment of `. env.sh`, with our prefix first and this run's domain."""
    # conftest: this run's own domain
    env = ros2cli_env(VENV, tmp, os.environ["ROS_DOMAIN_ID"])
    env["AMENT_PREFIX_PATH"] = f"{prefix}:{env['AMENT_PREFIX_PATH']}"
    env["PYTHONUNBUFFERED"] = "1"
    return env


def ros2(env, *args, timeout=20):
    return subprocess.run(
        [str(VENV / "bin" / "ros2"), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_ros2_run_topic_echo_and_param_set(tmp_path):
    prefix = tmp_path / "prefix"
    install = pip_install_prefix(REPO, prefix, tmp_path)
    assert install.returncode == 0, install.stderr
    assert (prefix / "lib" / "cst_ros" / "simulator_node").exists()
    env = ros2_env(prefix, tmp_path)
    # the console scripts run this interpreter; the installed copy comes first
    site = (
        prefix
        / "lib"
        / f"python{sys.version_info.major}.{sys.version_info.minor}"
        / "site-packages"
    )
    env["PYTHONPATH"] = str(site)
    assert ros2(env, "pkg", "prefix", "cst_ros").stdout.strip() == str(prefix)
    # a node's --help through the real `ros2 run`: its parameters, and no node started
    helped = ros2(env, "run", "cst_ros", "controller_node", "--help")
    assert helped.returncode == 0, helped.stderr
    assert (
        helped.stdout.startswith("usage: controller_node") and "  drive_seconds (" in helped.stdout
    )
    assert "[INFO]" not in helped.stdout + helped.stderr
    config = prefix / "share" / "cst_ros" / "config" / "mass_spring.yaml"
    # `ros2 run` does not forward signals: the supervisor stops the node through its process
    # group (SIGINT, after 10 s SIGTERM, then SIGKILL)
    out = LineBuffer()
    sup = Supervisor(env=env, discovery_range=None, output=out, sigint_timeout=10.0)
    sup.start(
        "ros2_run",
        [
            str(VENV / "bin" / "ros2"),
            "run",
            "cst_ros",
            "simulator_node",
            "--ros-args",
            "-r",
            "__ns:=/smoke",
            "-p",
            "role:=source",
            "-p",
            "samples:=50",
            "--params-file",
            str(config),
        ],
    )
    try:
        assert out.wait_for("model RPC on /smoke/model/request", 30), out.text()
        echo = ros2(
            env,
            "topic",
            "echo",
            "--once",
            "--field",
            "data",
            "--qos-reliability",
            "reliable",
            "--qos-durability",
            "transient_local",
            "/smoke/task_description",
            "std_msgs/msg/String",
        )
        assert echo.returncode == 0, echo.stderr
        assert '"kind": "single_mass"' in echo.stdout and '"role": "source"' in echo.stdout

        deadline = time.monotonic() + 15
        while True:  # the daemon may not list the node's parameter services yet
            res = ros2(env, "param", "set", "/smoke/simulator", "publish_rate", "12.5")
            if "Set parameter successful" in res.stdout or time.monotonic() > deadline:
                break
        assert "Set parameter successful" in res.stdout, res.stdout + res.stderr
        assert out.wait_for("publish_rate set to 12.5 Hz", 15.0), out.text()
        refused = ros2(env, "param", "set", "/smoke/simulator", "batch_size", "7")
        said = refused.stdout + refused.stderr  # ros2param prints the refusal on stderr
        assert "Setting parameter failed" in said and "read-only" in said, said
        assert out.wait_for("rejected parameter change: parameter 'batch_size' is read-only", 15.0)
        # the ranges, units and choices of the config dataclasses, as ros2cli shows them
        described = ros2(
            env, "param", "describe", "/smoke/simulator", "publish_rate", "source.features"
        ).stdout
        assert "transition messages per second [Hz]" in described, described
        assert "Min value: 0.01" in described and "Max value: 10000.0" in described, described
        assert "(one of: quadratic," in described and "Read only: true" in described, described
        too_fast = ros2(env, "param", "set", "/smoke/simulator", "publish_rate", "50000.0")
        said = too_fast.stdout + too_fast.stderr
        assert "Setting parameter failed" in said and "out of range" in said, said
        assert out.wait_for("parameter 'publish_rate': 50000.0 out of range [0.01, 10000.0]", 15.0)
        rate = ros2(env, "param", "get", "/smoke/simulator", "publish_rate").stdout
        assert "12.5" in rate, rate
        # by now the first change's copies, if any, would have been logged
        assert out.text().count("publish_rate set to 12.5 Hz") == 1, out.text()
        assert "Traceback" not in out.text()
    finally:
        rc = sup.stop()["ros2_run"]
        ros2(env, "daemon", "stop")
    assert rc == 0, out.text()
    assert "Traceback" not in out.text(), out.text()
