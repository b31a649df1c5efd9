"""How long a clean stop may take: the bounds that must stay in one order.

A stopped node hands its final ``/cst_ros/sent`` counts to the recorder and waits for the
acknowledgements (``FINAL_ACK_S``); a watchdog ends a stop that hangs (``WATCHDOG_S``);
faulthandler ends one stuck in C with the GIL held (``HARD_LIMIT_S``, armed one spin
period after the signal); all of it before whoever sent SIGINT escalates (``SIGINT_GRACE_S``:
the supervisor's, and what ``launch/cst_ros.launch.py`` gives ``ros2 launch``)::

    HEARTBEAT_S < FINAL_ACK_S < WATCHDOG_S < HARD_LIMIT_S < HARD_LIMIT_S + SPIN_PERIOD_S
                < SIGINT_GRACE_S

Change one and :func:`check_order` (run on import, pinned by test/test_shutdown.py) says
which bound it broke.
"""

from __future__ import annotations

# Fast DDS's default heartbeat period: a sample lost on the wire is resent only after the
# writer's next heartbeat, so the final wait must outlast one (cst-ros launch's profiles set
# 0.1 s, network.HEARTBEAT_PERIOD_NS; the default is what `ros2 launch` and a user's own
# profile get; with a 2 s wait, 2 of 20 soak runs ended without a simulator's final report)
HEARTBEAT_S = 3.0
# the wait for the final counts' acknowledgements after SIGINT
FINAL_ACK_S = 3.5
# after SIGTERM (a prompt stop: a process of the run died, so one reader may never ack):
# enough for what is queued to leave over shared memory, not for a repair round
PROMPT_ACK_S = 0.5
# the whole ordered shutdown, final acknowledgements included (a Python timer)
WATCHDOG_S = 4.4
# a C timer, for a shutdown stuck in C with the GIL held: faulthandler's (stacks, exit 1)
# until the work is done, then exit_timer's (one line, exit 0) for the DDS teardown, where
# Fast DDS 2.14 busy-waits in the participant's deletion (eProsima/Fast-DDS#6513)
HARD_LIMIT_S = 4.6
# the spin loop's wait: a signal is seen at most this late, before any bound above starts
SPIN_PERIOD_S = 0.2
# SIGINT -> SIGTERM escalation: the supervisor's sigint_timeout, and ros2 launch's
# sigterm_timeout (its default is 5 s too; the launch file names this one)
SIGINT_GRACE_S = 5.0


def check_order() -> None:
    """Raise ``ValueError`` naming the first pair of bounds out of order."""
    chain = (
        ("HEARTBEAT_S", HEARTBEAT_S),
        ("FINAL_ACK_S", FINAL_ACK_S),
        ("WATCHDOG_S", WATCHDOG_S),
        ("HARD_LIMIT_S", HARD_LIMIT_S),
        ("HARD_LIMIT_S + SPIN_PERIOD_S", HARD_LIMIT_S + SPIN_PERIOD_S),
        ("SIGINT_GRACE_S", SIGINT_GRACE_S),
    )
    for (low_name, low), (high_name, high) in zip(chain, chain[1:]):
        if not low < high:
            raise ValueError(
                f"shutdown bounds: {low_name} ({low:g} s) must be < {high_name} ({high:g} s)"
            )
    if not PROMPT_ACK_S < FINAL_ACK_S:
        raise ValueError("shutdown bounds: PROMPT_ACK_S must be < FINAL_ACK_S")


check_order()
