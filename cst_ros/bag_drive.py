"""The closed-loop drives of a recorded run (``cst-ros launch --drive``), read from its bag
and compared with the library.

Each leg of the controller's ``~/drive`` report names its policy, its start state and the
stamp of the start's ``joint_states`` message.  :func:`check_drives` takes the recorded
``joint_states`` from that one on, rebuilds the policy from the bag (pi_tr from the
recorded ``/pi_tr`` pairs, an FVI policy from the recorded ``<node>/psi``) and rolls it out
with the library (``core.policies.rollout``) on the system of the recorded task
description from the same start: with no process noise the states and the commands the
plant applied must be the same, bit for bit, as long as every command came in time.

A command that came after the plant's step (the controller counts them, ``applied_late``)
leaves the previous one applied for that step, and the trajectory then leaves the
library's.  So each leg is also checked step by step: the plant's step from every recorded
state with the command it applied gives the next recorded state, and every applied
command is the policy's action at its state or, late, the command in force before.

A task whose JointState view derives a variable (``System.unobserved``, the DC-motor
example's current) is compared through that view: the recorded states are what the
controller saw, the library's closed loop acts on the same view of its own true states
(:func:`view_rollout`), and the plant is replayed from the leg's true start.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from cst_ros.core.closed_loop import joint_view, state_from_joints
from cst_ros.core.features import Features
from cst_ros.core.policies import GreedyPolicy, rollout
from cst_ros.launch.graph import DRIVE_TOPIC
from cst_ros.ros import messages as wire

if TYPE_CHECKING:
    from cst_ros.core.experiment import Setup
    from cst_ros.core.policies import Policy
    from cst_ros.core.systems import System

JOINT_STATES = "/target/joint_states"


def read_drives(path: str | os.PathLike) -> tuple[dict | None, list, dict[str, Any]]:
    """(the last ~/drive report or None, the target's joint_states as (stamp, msg), the
    last message of every /pi_tr and */psi topic)."""
    from rclpy.serialization import deserialize_message

    from cst_ros.bag.reader import bag_info, iter_raw

    topics = [t["name"] for t in bag_info(path)["topics"]]
    wanted = {DRIVE_TOPIC: wire.DRIVE, JOINT_STATES: wire.JOINT_STATES, "/pi_tr": wire.PI_TR}
    wanted.update({t: wire.PSI for t in topics if t.endswith("/psi")})
    drive, states, latest = None, [], {}
    for m in iter_raw(path, topics=[t for t in wanted if t in topics]):
        msg = deserialize_message(m.data, wanted[m.topic].msg_type)
        if m.topic == DRIVE_TOPIC:
            drive = wire.decode_json_object(msg, DRIVE_TOPIC)
        elif m.topic == JOINT_STATES:
            states.append(((msg.header.stamp.sec, msg.header.stamp.nanosec), msg))
        else:
            latest[m.topic] = msg
    return drive, states, latest


def leg_trajectory(system: System, leg: dict, joint_states: list) -> tuple[np.ndarray, np.ndarray]:
    """The recorded states (T + 1, d) of a leg from its start message on, and the
    commands the plant applied (T,) (each message's effort: the step into it)."""
    stamps = [s for s, _ in joint_states]
    start = tuple(leg["start_stamp"])
    if start not in stamps:
        raise ValueError(f"{leg['policy']}: no joint_states with the start stamp {start}")
    i = stamps.index(start)
    msgs = [m for _, m in joint_states[i : i + leg["steps"] + 1]]
    if len(msgs) < leg["steps"] + 1:
        raise ValueError(f"{leg['policy']}: {len(msgs) - 1} of {leg['steps']} steps in the bag")
    states = np.array(
        [state_from_joints(system, m.name, m.position, m.velocity, m.effort) for m in msgs]
    )
    joint = system.actuated_joint
    applied = np.array([m.effort[list(m.name).index(joint)] for m in msgs[1:]])
    return states, applied


def leg_policy(setup: Setup, leg: dict, latest: dict) -> Policy:
    """The leg's policy rebuilt from the bag as the controller built it."""
    target = setup.target
    name = leg["policy"]
    if name == "pi_tr":
        rows = wire.decode_pi_tr(latest["/pi_tr"], validate=False)
        d = target.state_dim
        return setup.transferred_policy().fit_pairs(
            rows[:, :d], rows[:, d], target.actions, target.space()
        )
    node = name.removeprefix("fvi:")
    features, psi = wire.decode_psi(latest[f"{node}/psi"], validate=False)
    return GreedyPolicy(target, Features.for_system(features, target), psi, setup.config.gamma)


def check_drives(path: str | os.PathLike, setup: Setup) -> list[dict[str, Any]]:
    """Every leg of the bag's drive against the library's roll-out; one dict per leg:
    ``policy``, ``steps``, ``state_difference`` (max |recorded - library|),
    ``commands_differ`` (steps where the applied command is not the library's action),
    ``replay_difference`` (max |next recorded state - the plant's step from the recorded
    state with the applied command|), ``late`` (steps whose command was the previous one,
    not the policy's: it came late), ``reported_late`` (the controller's count of them),
    ``unexplained`` (steps whose command is neither the policy's nor the previous one),
    ``return`` / ``final_reward`` (as the controller reported them).  [] without a drive."""
    drive, joint_states, latest = read_drives(path)
    if drive is None:
        return []
    if "error" in drive:
        raise ValueError(f"{DRIVE_TOPIC}: the drive failed: {drive['error']}")
    out = []
    for leg in drive.get("legs", []):
        states, applied = leg_trajectory(setup.target, leg, joint_states)
        policy = leg_policy(setup, leg, latest)
        if setup.target.unobserved:
            start = np.asarray(leg["start"], dtype=float)
            lib_states, lib_actions = view_rollout(setup.target, policy, start, leg["steps"])
        else:
            lib_states, lib_actions = rollout(setup.target, policy, states[:1], leg["steps"])
        out.append(
            {
                "policy": leg["policy"],
                "steps": leg["steps"],
                "start": states[0].tolist(),
                "state_difference": float(np.max(np.abs(states - lib_states[:, 0]))),
                "commands_differ": int(np.sum(applied != lib_actions[:, 0])),
                **step_checks(setup.target, policy, states, applied, leg.get("start")),
                "reported_late": leg.get("applied_late", 0),
                "return": leg["return"],
                "final_reward": leg["final_reward"],
                "states": states,
                "applied": applied,
            }
        )
    return out


def step_checks(
    system: System,
    policy: Policy,
    states: np.ndarray,
    applied: np.ndarray,
    start: Sequence[float] | None = None,
) -> dict[str, float | int]:
    """A leg step by step: ``replay_difference``, max |states[t + 1] - the plant's step
    from states[t] with applied[t]|; ``late``, the steps whose command is the one in force
    before (0 after the reset) and not the policy's action at states[t]; ``unexplained``,
    those whose command is neither.  ``states`` (T + 1, d), ``applied`` (T,).

    A task whose view leaves variables out (``system.unobserved``): the recorded states are
    the controller's, so the plant is replayed from the leg's true ``start`` (d,) with the
    applied commands, and compared on the reported variables as the view shows them."""
    if system.unobserved and start is not None:
        true = np.asarray(start, dtype=float)[None, :]
        replayed = []
        for a in applied:  # one leg, a few hundred steps: not a hot path
            true = system.step(true, np.array([a]))
            replayed.append(state_from_joints(system, *joint_view(system, true[0], a)))
        replayed = np.array(replayed).reshape(states[1:].shape)
    else:
        replayed = system.step(states[:-1], applied)
    other = applied != policy.predict(states[:-1])
    before = np.r_[0.0, applied[:-1]]
    return {
        "replay_difference": float(np.max(np.abs(states[1:] - replayed), initial=0.0)),
        "late": int(np.sum(other & (applied == before))),
        "unexplained": int(np.sum(other & (applied != before))),
    }


def view_rollout(
    system: System, policy: Policy, start: np.ndarray, steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """The library's closed loop through the task's JointState view: from the true
    ``start`` (d,), the policy acts on each state as the view shows it (derived variables
    derived), the plant steps the true state.  (the seen states (T + 1, 1, d), the actions
    (T, 1)), in :func:`core.policies.rollout`'s layout."""
    true, a = np.asarray(start, dtype=float)[None, :], 0.0
    seen, actions = [], []
    for _ in range(steps + 1):  # one leg: not a hot path
        seen.append(state_from_joints(system, *joint_view(system, true[0], a)))
        if len(seen) > steps:
            break
        a = float(policy.predict(seen[-1][None, :])[0])
        actions.append(a)
        true = system.step(true, np.array([a]))
    return np.array(seen)[:, None, :], np.array(actions)[:, None]


__all__ = [
    "check_drives",
    "leg_policy",
    "leg_trajectory",
    "read_drives",
    "step_checks",
    "view_rollout",
]
