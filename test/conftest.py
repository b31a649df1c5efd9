"""Test-run setup shared by all tests.

Every pytest run gets its own free ROS_DOMAIN_ID with discovery limited to
this host, set before any test creates a ROS context, so parallel runs and
other ROS processes on the machine cannot cross-talk. Subprocesses started by
tests inherit it.
"""

import os
import sys
from pathlib import Path

import pytest


def pytest_configure(config):
    try:
        from cst_ros.ros.supervisor import pick_domain_id  # no rclpy import
    except ImportError:  # plain `pytest` puts test/ on sys.path, not the repo
        sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        from cst_ros.ros.supervisor import pick_domain_id
    # held for the whole session: the worker's tests use it on and off, and a later pick in
    # this process must not release it for another process to take (a fresh-clone run lost
    # test_a_joiner_... so: "ROS_DOMAIN_ID 66 already has participants")
    os.environ["ROS_DOMAIN_ID"] = str(pick_domain_id(hold=True))
    # started as a background job of a shell without job control, pytest inherits SIGINT
    # ignored, and so would every process a test starts: the SIGINT-first stops under test
    # would then wait for SIGTERM. A handled signal is reset to the default at exec.
    import signal

    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


# The longest test takes ~2 min; one stuck for this long is a hang, not a slow machine.
# faulthandler's timer is a C thread: it fires also while a thread holds the GIL in C (Fast
# DDS 2.14's participant deletion can busy-wait so, eProsima/Fast-DDS#6513), prints every
# thread's stack and ends the run, instead of CI waiting out its 90 minutes.
HUNG_TEST_S = 600


@pytest.fixture(autouse=True)
def _end_a_hung_test():
    import faulthandler

    faulthandler.dump_traceback_later(HUNG_TEST_S, exit=True, file=sys.__stderr__)
    yield
    faulthandler.cancel_dump_traceback_later()


def pytest_report_header(config):
    return (
        f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID')} "
        f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')}"
    )


# The session fixtures below are whole graph runs (~20 s each). Under pytest-xdist each is
# made once for all workers: the first worker that needs it runs it under a lock file in
# the session's shared temporary directory and leaves its result there as JSON; the other
# workers wait on the lock and read it. The tests that use a run can so go to any worker
# (grouping them on one worker made a serial tail of ~200 s, and a test that took its run
# by request.getfixturevalue escaped the group and ran it a second time).
def _shared_run(tmp_path_factory, name, make):
    import fcntl
    import json

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # pytest-N/, shared by the workers' popen-gwK/
    done, failed = root / f"{name}.json", root / f"{name}.failed"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if done.exists():
            return _from_json(json.loads(done.read_text()))
        if failed.exists():
            pytest.fail(f"the shared run {name} failed on another worker:\n{failed.read_text()}")
        workdir = root / name
        workdir.mkdir()
        try:
            result = make(workdir)
        except BaseException as exc:
            failed.write_text(f"{type(exc).__name__}: {exc}"[-6000:])
            raise
        done.write_text(json.dumps(_to_json(result)))
        return result


def _to_json(result):
    out = {k: str(v) if isinstance(v, Path) else v for k, v in result.items()}
    if result.get("seen") is not None:
        out["seen"] = {str(pid): sorted(addrs) for pid, addrs in result["seen"].items()}
    return out


def _from_json(data):
    data["dir"] = Path(data["dir"])
    if data.get("seen") is not None:
        data["seen"] = {int(pid): set(addrs) for pid, addrs in data["seen"].items()}
    return data


@pytest.fixture(scope="session")
def small_recorded_run(tmp_path_factory):
    """One recorded launch shared by the bag pipeline and the network tests (see
    common_helpers.small_recorded_run)."""
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    import common_helpers

    from cst_ros.ros.supervisor import pick_domain_id

    return _shared_run(
        tmp_path_factory,
        "small_recorded_run",
        lambda d: common_helpers.small_recorded_run(d, pick_domain_id()),
    )


@pytest.fixture(scope="session")
def cartpole_drive_run(tmp_path_factory):
    """A recorded small pendulum -> cart-pole launch with a drive (test_controller.py),
    flooded with pi_tr queries from a client outside the run (test_launch.py)."""
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    import common_helpers

    from cst_ros.ros.supervisor import pick_domain_id

    return _shared_run(
        tmp_path_factory,
        "cartpole_drive_run",
        lambda d: common_helpers.small_recorded_run(
            d, pick_domain_id(), experiment="pendulum_cartpole", flood=True
        ),
    )
