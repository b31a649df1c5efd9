"""Fixtures and utilities for the bag tests (imported by test_bag.py, not a conftest)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
HELPERS = Path(__file__).resolve().parent
PYTHON = sys.executable

# Fast DDS repairs a sample that arrived before its reader matched the writer at the next
# writer heartbeat, 3 s by default.  The tests' processes use 50 ms so acknowledgement
# waits are quick; it changes timing only, not what is delivered.
_FASTDDS_XML = """<?xml version="1.0" encoding="UTF-8"?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <publisher profile_name="bag_test_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>50000000</nanosec></heartbeatPeriod>
    </times>
  </publisher>
</profiles>
"""


def ros2_decoder_factory():
    """Return mcap_ros2's DecoderFactory, taught rosidl's ``_Event`` type names.

    mcap_ros2 0.6 vendors a rosidl_adapter that predates service introspection:
    it accepts the ``_Request``/``_Response`` suffixes rosidl derives but not
    ``_Event`` (Iron+), so ``std_srvs/srv/SetBool_Event`` fails its name check
    before any parsing.  Only that check is extended; parsing and CDR decoding
    stay mcap_ros2's own.
    """
    from mcap_ros2._vendor.rosidl_adapter import parser
    from mcap_ros2.decoder import DecoderFactory

    if not getattr(parser, "_bag_test_event_names", False):
        original = parser.is_valid_message_name

        def is_valid_message_name(name):
            if isinstance(name, str) and name.endswith("_Event"):
                name = name[: -len("_Event")]
            return original(name)

        parser.is_valid_message_name = is_valid_message_name
        parser._bag_test_event_names = True
    return DecoderFactory()


def decode_all(path) -> dict[str, list]:
    """Decode every message of a bag with mcap_ros2; return topic -> decoded messages."""
    from mcap.reader import make_reader

    out: dict[str, list] = {}
    with open(path, "rb") as handle:
        reader = make_reader(handle, decoder_factories=[ros2_decoder_factory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message, decoded))
    return out


@pytest.fixture(scope="session")
def ros_env(tmp_path_factory) -> dict[str, str]:
    """Environment for ROS child processes: own domain, localhost only, fast heartbeats."""
    xml = tmp_path_factory.mktemp("fastdds") / "profiles.xml"
    xml.write_text(_FASTDDS_XML)
    env = dict(os.environ)
    env.update(
        # test/conftest.py picks a free domain for the run; standalone, derive one.
        ROS_DOMAIN_ID=os.environ.get("ROS_DOMAIN_ID") or str(100 + os.getpid() % 100),
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
        FASTRTPS_DEFAULT_PROFILES_FILE=str(xml),
        PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")])),
        PYTHONUNBUFFERED="1",
    )
    env.pop("ROS_LOCALHOST_ONLY", None)
    return env


class Processes:
    """Start child processes and make sure each one (by its own PID) is gone at teardown."""

    def __init__(self, env: dict[str, str]):
        self.env = env
        self.started: list[subprocess.Popen] = []

    def start(self, args: list[str], log: Path = None, **kwargs) -> subprocess.Popen:
        if log is not None:
            handle = open(log, "w")
            kwargs.setdefault("stdout", handle)
            kwargs.setdefault("stderr", subprocess.STDOUT)
        proc = subprocess.Popen([PYTHON, *args], env=self.env, cwd=ROOT, text=True, **kwargs)
        self.started.append(proc)
        return proc

    def stop_all(self) -> None:
        for proc in self.started:
            if proc.poll() is None:
                proc.kill()  # SIGKILL to this PID only
                proc.wait(timeout=10)


@pytest.fixture(scope="module")
def procs(ros_env):
    """A :class:`Processes` whose leftovers are killed when the module's tests are done."""
    tracker = Processes(ros_env)
    yield tracker
    tracker.stop_all()


def talker_args(*extra: str) -> list[str]:
    return [str(HELPERS / "talker.py"), *extra]


def listener_args(*extra: str) -> list[str]:
    return [str(HELPERS / "listener.py"), *extra]


def recorder_args(output: Path, *params: str) -> list[str]:
    args = ["-m", "cst_ros.bag.recorder", "--ros-args", "-p", f"output:={output}"]
    for param in params:
        args += ["-p", param]
    return args


def read_json_line(proc: subprocess.Popen, timeout: float) -> dict:
    """Wait for ``proc`` to exit (successfully) and return its last stdout line as JSON."""
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, f"{proc.args} exited with {proc.returncode}: {out}"
    return json.loads(out.strip().splitlines()[-1])


def wait_for(condition: Callable[[], bool], timeout: float, what: str, poll: float = 0.02) -> None:
    """Poll ``condition`` until it holds (a state change, not a fixed delay)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)
