"""The one supervisor and the one shutdown path: wait_until ends with one line when a
process ends, stop() keeps an order, signal handlers come back, a failing callback of a
BackgroundNode is logged and reported and the node keeps spinning."""

import os
import signal
import sys
import threading
import time

import pytest
from common_helpers import Lines

from cst_ros.ros.early_signals import stop_on_signals
from cst_ros.ros.supervisor import ProcessEnded, Supervisor, process_alive

SLEEPER = ["sleep", "60"]


def test_wait_until_returns_the_predicate_value_and_times_out_with_a_message():
    with Supervisor(output=Lines()) as sup:
        sup.start("sleeper", SLEEPER)
        box = []
        threading.Timer(0.2, lambda: (box.append("yes"), sup.notify())).start()
        t0 = time.monotonic()
        assert sup.wait_until(lambda: box and box[0], timeout=10, poll=5.0) == "yes"
        assert time.monotonic() - t0 < 2.0  # woken by notify(), not by the 5 s poll
        with pytest.raises(TimeoutError, match=r"timed out after 0.3 s waiting for nothing"):
            sup.wait_until(lambda: False, timeout=0.3, what="nothing")


def test_wait_until_ends_with_one_line_when_a_process_ends():
    out = Lines()
    with Supervisor(output=out) as sup:
        sup.start("sleeper", SLEEPER)
        sup.start("failing", [sys.executable, "-c", "print('bad config'); raise SystemExit(3)"])
        t0 = time.monotonic()
        with pytest.raises(ProcessEnded) as info:
            sup.wait_until(lambda: False, timeout=30, poll=5.0)
        assert time.monotonic() - t0 < 5.0  # woken by the reaper, not the poll or timeout
        assert info.value.names == ["failing"]
        assert str(info.value) == f"failing (pid {sup.processes['failing'].pid}) " + (
            "exited with code 3: bad config"
        )
        assert sup.ended() == str(info.value)
        assert sup.returncodes()["sleeper"] is None


def test_a_stopped_process_is_named_and_a_stop_still_stops_it():
    from cst_ros.ros.supervisor import FROZEN_AFTER_S

    with Supervisor(output=Lines()) as sup:
        frozen = sup.start("frozen", SLEEPER)
        sup.start("fine", SLEEPER)
        os.kill(frozen.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        with pytest.raises(ProcessEnded) as info:
            sup.wait_until(lambda: False, timeout=30)
        assert FROZEN_AFTER_S <= time.monotonic() - t0 < FROZEN_AFTER_S + 3
        assert info.value.names == ["frozen"]
        assert str(info.value).startswith(f"frozen (pid {frozen.pid}) stopped responding")
        t1 = time.monotonic()
        # SIGINT alone waits for a SIGCONT; the stop sends one: no SIGKILL needed
        assert sup.stop() == {"frozen": -signal.SIGINT, "fine": -signal.SIGINT}
        assert time.monotonic() - t1 < sup.sigint_timeout
    assert not process_alive(frozen.pid)


def test_stop_of_some_processes_first_keeps_the_others_running():
    with Supervisor(output=Lines()) as sup:
        first = sup.start("first", SLEEPER)
        last = sup.start("last", SLEEPER)
        assert sup.stop(["first"]) == {"first": -signal.SIGINT}
        assert not process_alive(first.pid) and process_alive(last.pid)
        codes = sup.stop()
        assert codes == {"first": -signal.SIGINT, "last": -signal.SIGINT}
    assert not process_alive(last.pid)


def test_a_prompt_stop_begins_with_sigterm():
    with Supervisor(output=Lines()) as sup:
        sup.start("a", SLEEPER)
        sup.start("b", SLEEPER)
        assert sup.stop(["a"], prompt=True) == {"a": -signal.SIGTERM}
        assert sup.stop(["b"]) == {"b": -signal.SIGINT}


def test_stop_on_signals_sets_the_event_and_restores_the_handlers():
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    seen = []
    with stop_on_signals(seen.append) as stop:
        assert not stop.is_set()
        os.kill(os.getpid(), signal.SIGTERM)
        deadline = time.monotonic() + 5
        while not stop.is_set() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert stop.is_set() and seen == [signal.SIGTERM]
        os.kill(os.getpid(), signal.SIGINT)  # no KeyboardInterrupt inside the block
        time.sleep(0.1)
        assert stop.signum == signal.SIGTERM  # the first one: a prompt stop (run_node)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


def test_a_failing_callback_of_a_background_node_is_logged_reported_and_spinning_goes_on(
    capfd,
):
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    from std_msgs.msg import String

    from cst_ros.ros.background import BackgroundNode
    from cst_ros.ros.messages import reliable_qos

    errors, got = [], []
    bg = BackgroundNode("_test_failing_callback", on_error=errors.append)
    try:

        def cb(msg):
            got.append(msg.data)
            if msg.data == "bad":
                raise ValueError("cannot read 'bad'")

        bg.node.create_subscription(String, "/_test_failing_callback", cb, reliable_qos())
        pub = bg.node.create_publisher(String, "/_test_failing_callback", reliable_qos())
        deadline = time.monotonic() + 10
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        for data in ("bad", "good"):
            pub.publish(String(data=data))
        deadline = time.monotonic() + 10
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert got == ["bad", "good"]  # still spinning after the failure
        assert [str(e) for e in errors] == ["cannot read 'bad'"]
        assert str(bg.error) == "cannot read 'bad'"
    finally:
        bg.close()
    err = capfd.readouterr().err
    assert "_test_failing_callback: a callback failed: ValueError: cannot read 'bad'" in err


def test_two_processes_picking_at_once_get_different_domains():
    # a pick is reserved on the host for a while: a second process does not get it before
    # the first has started a participant there (parallel test workers collided so)
    import subprocess
    import sys

    # the same random order in every process: without the reservation all six would pick
    # the same domain
    code = (
        "import random, sys; from cst_ros.ros.supervisor import pick_domain_id; "
        "print(pick_domain_id(random.Random(0)), flush=True); sys.stdin.readline()"
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        for _ in range(6)
    ]
    try:
        picked = [int(p.stdout.readline()) for p in procs]
    finally:
        for p in procs:
            p.communicate("\n", timeout=30)
    assert len(set(picked)) == len(picked), picked


@pytest.mark.parametrize("hold", [True, False])
def test_a_held_pick_stays_reserved_after_later_picks_of_its_process(hold):
    # a test worker's own domain is used on and off all session; when a later pick of the
    # worker released it, another worker took it between two uses (a fresh-clone run lost
    # a test so: "ROS_DOMAIN_ID 66 already has participants")
    import subprocess
    import sys

    from cst_ros.ros import supervisor

    code = (
        "import random, sys; from cst_ros.ros import supervisor as s; s.RESERVE_S = 0.0; "
        f"a = s.pick_domain_id(random.Random(0), hold={hold}); "
        "b = s.pick_domain_id(random.Random(1)); print(a, b, flush=True); sys.stdin.readline()"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        a, b = (int(v) for v in proc.stdout.readline().split())
        assert a != b
        # the later pick's reservation is the process's in both cases
        assert not supervisor._reserve(b, 0.0)
        taken = supervisor._reserve(a, 0.0)  # True: the process let it go
        if taken:
            supervisor._release(a)
        assert taken is not hold
    finally:
        proc.communicate("\n", timeout=30)
