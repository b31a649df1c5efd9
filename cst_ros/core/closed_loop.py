"""Closed-loop control with the learned policies: which one drives, how fast, how well.

The controller node (``cst_ros/nodes/controller_node.py``) is a thin shell over this:

* :class:`PolicySwitch` holds the policy that acts now and decides the swaps: ``best``
  takes pi_tr at once, then the greedy policy of each FVI result that scores higher
  than the one acting (pi_tr has no score of its own in the graph, so the first FVI
  policy with a result replaces it);
* :class:`Deadlines` counts control periods whose command went out late and keeps the
  state-to-command latencies;
* :func:`state_from_joints` reads a task's state from its ``sensor_msgs/JointState`` view
  and :func:`check_box` refuses one far outside the task's box;
* :func:`closed_loop_summary` scores a driven trajectory as evaluation scores a roll-out.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .evaluation import step_rewards

if TYPE_CHECKING:
    from .policies import Policy
    from .systems import System


@dataclass(frozen=True)
class Candidate:
    """A policy that may drive: its name (``pi_tr``, ``fvi:/target/fvi_transfer``), the
    object with ``predict(states) -> actions``, and its evaluation score (None: none)."""

    name: str
    policy: Any
    score: float | None = None


class PolicySwitch:
    """The acting policy of a controller, by its ``policy`` parameter.

    Parameters
    ----------
    mode : ``pi_tr``, ``fvi:<node>`` (only that node's policy) or ``best``.
    """

    def __init__(self, mode: str = "best"):
        if mode not in ("best", "pi_tr") and not (mode.startswith("fvi:") and len(mode) > 4):
            raise ValueError(f"policy: expected 'best', 'pi_tr' or 'fvi:<node>', got {mode!r}")
        self.mode = mode
        self.current: Candidate | None = None
        self.swaps = 0
        self.seen: dict[str, float | None] = {}  # every candidate offered, by name

    def wants(self, name: str) -> bool:
        """Whether a candidate of this name can ever act in this mode."""
        return self.mode == "best" or self.mode == name

    def offer(self, candidate: Candidate) -> bool:
        """Take ``candidate`` if it should act from now on; True if it was taken.

        A new version of the acting policy (same name) always replaces it; ``best``
        takes another FVI policy only with a higher score than the acting one's."""
        if not self.wants(candidate.name):
            return False
        self.seen[candidate.name] = candidate.score
        cur = self.current
        if cur is None or cur.name == candidate.name or self.mode != "best":
            take = True
        elif candidate.name == "pi_tr":
            take = False  # an FVI policy acts: pi_tr has no score to beat it with
        elif cur.name == "pi_tr":
            take = True
        else:
            take = candidate.score is not None and (
                cur.score is None or candidate.score > cur.score
            )
        if take:
            if cur is not None:
                self.swaps += 1
            self.current = candidate
        return take


class Deadlines:
    """State-to-command latencies [s] and missed control periods.

    A period is missed when its command goes out later than ``period`` seconds after its
    state was received (the next state, and the plant's next step, come then).  The
    percentiles are over the last ``keep`` commands (a ring buffer: a summary costs the
    same after an hour as after a minute)."""

    def __init__(self, period: float, keep: int = 6000):
        self.period = float(period)
        self._ring = np.empty(int(keep))
        self.misses = 0
        self.commands = 0

    def add(self, latency: float) -> None:
        self._ring[self.commands % self._ring.size] = latency
        self.commands += 1
        if latency > self.period:
            self.misses += 1

    def summary(self) -> dict[str, float | int]:
        """commands, misses and p50 / p99 / max latency in ms (NaN before a command)."""
        lat = self._ring[: min(self.commands, self._ring.size)] * 1e3
        p50, p99, top = (
            (float(np.percentile(lat, 50)), float(np.percentile(lat, 99)), float(lat.max()))
            if lat.size
            else (float("nan"),) * 3
        )
        return {
            "commands": self.commands,
            "misses": self.misses,
            "latency_p50_ms": p50,
            "latency_p99_ms": p99,
            "latency_max_ms": top,
        }


def state_from_joints(
    system: System, names: Sequence[str], position: Sequence[float], velocity: Sequence[float]
) -> np.ndarray:
    """The state (d,) in ``system.state_names`` order from a JointState view.

    Every joint of ``system.joints`` must be there (others are ignored, any order), with
    finite values; otherwise ValueError.
    """
    names = list(names)
    if not (len(position) == len(velocity) == len(names)):
        raise ValueError(
            f"name, position and velocity must have one entry per joint, got "
            f"{len(names)}, {len(position)}, {len(velocity)}"
        )
    want = [j[0] for j in system.joints]
    missing = [j for j in want if j not in names]
    if missing:
        raise ValueError(f"joint(s) {missing} missing; the task has {want}")
    state = np.empty(system.state_dim)
    for joint, pos_var, vel_var in system.joints:
        i = names.index(joint)
        state[system.state_names.index(pos_var)] = position[i]
        state[system.state_names.index(vel_var)] = velocity[i]
    if not np.all(np.isfinite(state)):
        raise ValueError(f"non-finite state {state.tolist()}")
    return state


def check_box(system: System, state: np.ndarray, box_margin: float = 3.0) -> None:
    """ValueError if ``state`` (d,) lies beyond the task's box by more than ``box_margin``
    box widths in some variable (angles excepted: wrapped, any finite one is one).

    The box is where states are sampled, not a limit of the system: a controlled
    trajectory leaves it (the library's roll-outs by up to 1.75 widths), so only a state far
    beyond it is refused -- one the policies were never fitted near, or a unit error."""
    width = system.state_high - system.state_low
    low, high = system.state_low - box_margin * width, system.state_high + box_margin * width
    out = (state < low) | (state > high)
    out[[system.state_names.index(a) for a in system.angle_names]] = False
    if out.any():
        bad = [system.state_names[i] for i in np.flatnonzero(out)]
        raise ValueError(
            f"{', '.join(bad)} = {state[out].tolist()} beyond the task's box by more than "
            f"{box_margin:g} box width(s) ([{low[out].tolist()}, {high[out].tolist()}])"
        )


def act(policy: Policy, system: System, state: np.ndarray) -> float:
    """One action of ``policy`` at ``state`` (d,), checked to be in the action set."""
    a = float(np.asarray(policy.predict(state[None, :]), dtype=float).ravel()[0])
    if not np.any(system.actions == a):
        raise ValueError(
            f"the policy chose {a!r}, not in the action set {system.actions.tolist()}"
        )
    return a


def closed_loop_summary(system: System, states: np.ndarray, actions: np.ndarray) -> dict:
    """Score a driven trajectory: states (T + 1, d) with states[0] the start, actions (T,).

    ``return`` is the sum of the T per-step rewards (as evaluation's ``return``),
    ``final_reward`` the last one, ``mean_reward`` their mean."""
    states = np.asarray(states, dtype=float)
    actions = np.asarray(actions, dtype=float)
    if states.ndim != 2 or actions.shape != (states.shape[0] - 1,) or actions.size == 0:
        raise ValueError(
            f"expected states (T + 1, d) and actions (T,) with T >= 1, got {states.shape} "
            f"and {actions.shape}"
        )
    r = step_rewards(system, states[:, None, :], actions[:, None])[:, 0]
    return {
        "steps": int(actions.size),
        "return": float(r.sum()),
        "final_reward": float(r[-1]),
        "mean_reward": float(r.mean()),
    }


__all__ = [
    "Candidate",
    "Deadlines",
    "PolicySwitch",
    "act",
    "check_box",
    "closed_loop_summary",
    "state_from_joints",
]
