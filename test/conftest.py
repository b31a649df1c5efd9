"""Test-run setup shared by all tests.

Every pytest run gets its own free ROS_DOMAIN_ID with discovery limited to
this host, set before any test creates a ROS context, so parallel runs and
other ROS processes on the machine cannot cross-talk. Subprocesses started by
tests inherit it.
"""

import os
import sys

import pytest


def pytest_configure(config):
    try:
        from cst_ros.ros.supervisor import pick_domain_id  # no rclpy import
    except ImportError:  # plain `pytest` puts test/ on sys.path, not the repo
        sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        from cst_ros.ros.supervisor import pick_domain_id
    os.environ["ROS_DOMAIN_ID"] = str(pick_domain_id())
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


# The session fixtures below are whole graph runs (~20 s each): under pytest-xdist every
# test that uses one goes to the same worker, so that each run happens once.
SHARED_RUNS = ("small_recorded_run", "cartpole_drive_run")


def pytest_collection_modifyitems(config, items):
    if not config.pluginmanager.hasplugin("xdist"):
        return
    for item in items:
        runs = [f for f in SHARED_RUNS if f in getattr(item, "fixturenames", ())]
        if runs:
            item.add_marker(pytest.mark.xdist_group("+".join(runs)))


def pytest_report_header(config):
    return (
        f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID')} "
        f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')}"
    )


@pytest.fixture(scope="session")
def small_recorded_run(tmp_path_factory):
    """One recorded launch shared by the bag pipeline and the network tests (see
    common_helpers.small_recorded_run): a graph run costs ~20 s."""
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    import common_helpers

    from cst_ros.ros.supervisor import pick_domain_id

    return common_helpers.small_recorded_run(tmp_path_factory.mktemp("run"), pick_domain_id())


@pytest.fixture(scope="session")
def cartpole_drive_run(tmp_path_factory):
    """A recorded small pendulum -> cart-pole launch with a drive (test_controller.py),
    flooded with pi_tr queries from a client outside the run (test_launch.py)."""
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    import common_helpers

    from cst_ros.ros.supervisor import pick_domain_id

    return common_helpers.small_recorded_run(
        tmp_path_factory.mktemp("cartpole"),
        pick_domain_id(),
        experiment="pendulum_cartpole",
        flood=True,
    )
