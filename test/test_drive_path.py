"""Every shipped task -- the four built-ins, every gymnasium kind, the example package's
DC-motor pendulum -- through the drive path of ``--drive``, in one process (no node
start-ups: ~1 s for all of them).

Per task, two legs of a drive, each from the start the simulator's ``reset_seed`` gives
(``closed_loop.reset_start``, as simulator_node's ``~/reset`` draws it): the plant's state
as the simulator publishes it (``closed_loop.joint_view``) in a real
``sensor_msgs/JointState``, serialized and read back as the controller reads it
(``state_from_joints`` with the effort, ``check_box``, ``act``), the controller's drive
bookkeeping (``Drive`` / ``Leg``, ``leg_steps``: an episodic task one whole episode), and
the plant stepped as the simulator steps it (``sample_step``).  The node processes around
these functions are driven by the recorded launches (test_controller.py, the example and
gymnasium launches of test_example_tasks.py).
"""

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
pytest.importorskip("gymnasium", reason="gymnasium is not installed")

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from cst_ros.core import gym_tasks  # noqa: E402
from cst_ros.core.closed_loop import (  # noqa: E402
    Candidate,
    Drive,
    act,
    check_box,
    joint_view,
    leg_steps,
    reset_start,
    state_from_joints,
)
from cst_ros.core.systems import SYSTEMS  # noqa: E402
from cst_ros.core.tasks import make_system  # noqa: E402
from cst_ros.ros.arrays import joint_state_msg  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "cst_ros_dcmotor"
EXAMPLE_KIND = "cst_ros_dcmotor.pendulum:DCMotorPendulum"
SHIPPED = [*SYSTEMS, *gym_tasks.kinds(), EXAMPLE_KIND]


class Switching:
    """A state feedback policy: the lowest action where ``var`` is above 0, else the
    highest (``sign`` -1 the other way round)."""

    def __init__(self, system, sign=1.0):
        self.low, self.high, self.sign = system.actions[0], system.actions[-1], sign

    def predict(self, states):
        return np.where(self.sign * states[:, 0] > 0, self.low, self.high)


@pytest.fixture(autouse=True)
def _example_importable(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLE))


def drive_leg(system, drive, start, rng):
    """One leg through the drive path; (the plant's true states, the controller's)."""
    leg = drive.begin_leg(start)
    state, applied, t = start.copy(), 0.0, 0
    true, seen = [], []
    joint = [j[0] for j in system.joints].index(system.actuated_joint)
    while True:
        t += 1
        msg = joint_state_msg(*joint_view(system, state, applied))
        msg.header.stamp.sec = t
        msg = deserialize_message(serialize_message(msg), JointState)
        s = state_from_joints(system, msg.name, msg.position, msg.velocity, msg.effort)
        check_box(system, s)
        a = act(leg.candidate.policy, system, s)
        true.append(state)
        seen.append(s)
        if leg.add(s, a, msg.effort[joint], (t, 0), 1e-4):
            break
        state = system.sample_step(state[None], np.array([a]), rng)[0]
        applied = a
    return np.array(true), np.array(seen)


@pytest.mark.parametrize("kind", SHIPPED)
def test_every_shipped_task_drives_two_legs_from_the_same_start(kind):
    system = make_system(kind)
    steps = leg_steps(system, seconds=2.0)
    candidates = [Candidate("a", Switching(system)), Candidate("b", Switching(system, -1.0))]
    drive = Drive(system, candidates, steps)
    rng = np.random.default_rng(0)
    legs = []
    for _ in candidates:
        start = reset_start(system, 7)[0]  # the simulator's reset with reset_seed 7
        true, seen = drive_leg(system, drive, start, rng)
        legs.append((true, seen, drive.end_leg()))
    assert drive.finished
    (_, _, first), (_, _, second) = legs
    assert first["start"] == second["start"] == reset_start(system, 7)[0].tolist()
    derived = [system.state_names.index(n) for n, how in system.unobserved if how == "derived"]
    reported = np.setdiff1d(np.arange(system.state_dim), derived)
    for true, seen, report in legs:
        assert report["refused"] == {"view": 0, "stamp": 0, "box": 0, "action": 0}, kind
        assert report["not_commanded"] == 0 and report["applied_late"] == 0, kind
        # every reported variable reaches the controller as the plant has it
        assert np.array_equal(seen[:, reported], true[:, reported]), kind
        assert np.array_equal(np.array(report["states"]), seen), kind
        if system.episodic and system.max_episode_steps is not None:
            # one whole episode: to a terminal state, or to the task's own truncation
            assert steps == system.max_episode_steps
            end = report["episode_end"]
            assert end in ("terminal", "truncated"), report
            if end == "terminal":
                assert system.terminal(seen[-1:])[0] and not system.terminal(seen[:-1]).any()
            else:
                assert report["steps"] == steps
        else:
            assert report["steps"] == steps == round(2.0 / system.dt), kind
    if derived:  # the example: the current the view leaves out is derived, not made up
        assert kind == EXAMPLE_KIND and np.all(np.isfinite(legs[0][1]))


def test_the_old_example_view_is_refused_and_never_read_from_memory():
    from cst_ros_dcmotor.pendulum import DCMotorPendulum

    from cst_ros.core.tasks import check_task_class

    class Uncovered(DCMotorPendulum):  # the example before: the current not in the view
        unobserved = ()

    with pytest.raises(ValueError, match="leaves 'current' uncovered and undeclared"):
        check_task_class(Uncovered, "uncovered")
    # built without the contract check, the view still never yields a made-up current
    with pytest.raises(ValueError, match=r"not finite: current = nan"):
        state_from_joints(Uncovered(), ["pendulum"], [0.1], [0.2], [12.0])
    # the fixed example derives it, and needs the applied voltage to
    fixed = DCMotorPendulum()
    s = state_from_joints(fixed, ["pendulum"], [0.1], [0.2], [12.0])
    assert s[2] == (12.0 - fixed.motor_constant * 0.2) / fixed.resistance
    with pytest.raises(ValueError, match=r"current = nan \(derived: the message has no effort"):
        state_from_joints(fixed, ["pendulum"], [0.1], [0.2])
