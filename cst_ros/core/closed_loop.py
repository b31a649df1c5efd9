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
* :func:`closed_loop_summary` scores a driven trajectory as evaluation scores a roll-out;
* :class:`Phase`, :class:`Leg` and :class:`Drive` are a drive's state machine (``--drive``):
  every leg from the same reset state, for a fixed number of steps or, on an episodic
  task, one whole episode;
* :class:`Refusals` counts the states and actions the controller refused, by reason.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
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


def policy_problem(mode: object) -> str | None:
    """Why ``mode`` is no ``policy`` value (one line), or None."""
    if isinstance(mode, str) and (
        mode in ("best", "pi_tr")
        or (mode.startswith("fvi:") and len(mode) > 4 and " " not in mode)
        or (mode.startswith("file:") and len(mode) > 5)
    ):
        return None
    return (
        f"policy: expected 'best', 'pi_tr', 'fvi:<FVI node, e.g. /target/fvi_transfer>' or "
        f"'file:<policy file>', got {mode!r}"
    )


class PolicySwitch:
    """The acting policy of a controller, by its ``policy`` parameter.

    Parameters
    ----------
    mode : ``pi_tr``, ``fvi:<node>`` (only that node's policy), ``file:<path>`` (a policy
        file's) or ``best``.
    """

    def __init__(self, mode: str = "best"):
        problem = policy_problem(mode)
        if problem:
            raise ValueError(problem)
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


def joint_view(
    system: System, state: np.ndarray, applied: float
) -> tuple[list[str], list[float], list[float], list[float]]:
    """The task's ``sensor_msgs/JointState`` view of ``state`` (d,): (name, position,
    velocity, effort), one entry per joint of ``system.joints``; the effort of the
    actuated joint is ``applied``, the command of the step into ``state`` (others 0)."""
    state = np.asarray(state, dtype=float).ravel()
    index = system.state_names.index
    names = [j[0] for j in system.joints]
    position = [float(state[index(j[1])]) for j in system.joints]
    velocity = [float(state[index(j[2])]) for j in system.joints]
    effort = [float(applied) if j[0] == system.actuated_joint else 0.0 for j in system.joints]
    return names, position, velocity, effort


def state_from_joints(
    system: System,
    names: Sequence[str],
    position: Sequence[float],
    velocity: Sequence[float],
    effort: Sequence[float] = (),
) -> np.ndarray:
    """The state (d,) in ``system.state_names`` order from a JointState view.

    Every joint of ``system.joints`` must be there (others are ignored, any order); the
    variables the view does not report are ``system.unobserved``'s constants, or derived
    by the task from the reported ones and the applied command (the actuated joint's
    ``effort``; NaN where the message has none).  ValueError naming the variable if one is
    not finite (missing, or a derivation without what it needs): a state is never built
    from memory.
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
    index = system.state_names.index
    state = np.full(system.state_dim, np.nan)
    for joint, pos_var, vel_var in system.joints:
        i = names.index(joint)
        state[index(pos_var)] = position[i]
        state[index(vel_var)] = velocity[i]
    derived = False
    for var, how in system.unobserved:
        if how == "derived":
            derived = True
        else:
            state[index(var)] = how
    if derived:
        i = names.index(system.actuated_joint)
        applied = float(effort[i]) if len(effort) == len(names) else np.nan
        state = np.asarray(system.derive_unobserved(state[None, :], np.array([applied])))[0]
    bad = ~np.isfinite(state)
    if bad.any():
        how = dict(system.unobserved)
        no_effort = derived and not np.isfinite(applied)

        def why(name):
            if how.get(name) == "derived":
                return f" (derived{': the message has no effort' if no_effort else ''})"
            return f" ({how[name]})" if name in how else ""

        raise ValueError(
            "not finite: "
            + ", ".join(
                f"{system.state_names[k]} = {float(state[k])!r}{why(system.state_names[k])}"
                for k in np.flatnonzero(bad)
            )
        )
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


class Phase(Enum):
    """What the controller does now (one at a time; ``--drive`` goes down the list)."""

    COMMANDING = "commanding"  # no drive: command with the acting policy, forever
    WAITING = "waiting"  # a drive: for its final policy (best: every candidate's result)
    STARTING = "starting"  # a leg's start: the simulator's reset_seed set, then ~/reset
    DRIVING = "driving"  # a leg: one command per state until its last step
    DONE = "done"  # the drive ended (or failed): no more commands


REFUSALS = ("view", "stamp", "box", "action")  # what a state or an action is refused for


class Refusals:
    """Refused states and actions by reason: ``view`` (not a state of the task: a joint
    or variable missing, non-finite), ``stamp`` (not after the last one), ``box`` (far
    beyond the task's box), ``action`` (the policy's action not in the action set)."""

    def __init__(self):
        self.by_reason = dict.fromkeys(REFUSALS, 0)

    def add(self, reason: str) -> None:
        self.by_reason[reason] += 1

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())

    def text(self) -> str:
        """'0', or e.g. '656 (box 650, view 6)'."""
        parts = [f"{r} {n}" for r, n in self.by_reason.items() if n]
        return f"{self.total} ({', '.join(parts)})" if parts else "0"


def goal_region(
    system: System, rng: np.random.Generator, n: int = 20_000, top: float = 0.05
) -> tuple[float, float, dict[str, tuple[float, float]]]:
    """Where the reward is near its best, estimated on ``n`` states of the box (a
    transition reward: ``n // 20`` transitions with random actions).

    Returns (best, worst, bands): the highest and lowest reward seen, and per state
    variable the range [low, high] its value spans over the states whose reward is within
    ``top`` of the reward range below the best -- the goal region's projection, given only
    where it is narrower than half the box (an angle of cos(theta): theta's band; a goal
    that no variable bounds: none)."""
    if system.state_reward:
        s = system.sample_states(rng, n)
        r = system.reward(s)
    else:
        s = system.sample_states(rng, max(1, n // 20))
        a = system.actions[rng.integers(system.n_actions, size=s.shape[0])]
        r = system.transition_reward(s, a, system.step(s, a))
    best, worst = float(r.max()), float(r.min())
    bands: dict[str, tuple[float, float]] = {}
    if best > worst:
        near = s[r >= best - top * (best - worst)]
        width = system.state_high - system.state_low
        for i, name in enumerate(system.state_names):
            low, high = float(near[:, i].min()), float(near[:, i].max())
            if high - low < 0.5 * width[i]:
                bands[name] = (low, high)
    return best, worst, bands


def reset_start(system: System, rng: np.random.Generator | int) -> np.ndarray:
    """The live system's start state (1, d) at a reset: from the task's start distribution,
    with ``rng`` (the live generator's next draw) or, an int, the one state that seed gives
    (the simulator's ``reset_seed``: every leg of a drive from the same start)."""
    if not isinstance(rng, np.random.Generator):
        rng = np.random.default_rng(int(rng))
    return system.sample_start_states(rng, 1)


def leg_steps(system: System, seconds: float = 0.0, steps: int = 0) -> int:
    """The longest a drive's leg lasts [control steps]: ``steps`` if > 0, else ``seconds``
    rounded to whole periods (at least one); an episodic task with an episode limit drives
    one whole episode instead, up to ``max_episode_steps`` (its own truncation; a terminal
    state ends it sooner: :meth:`Leg.add`)."""
    if system.episodic and system.max_episode_steps is not None:
        return int(system.max_episode_steps)
    if steps > 0:
        return int(steps)
    if seconds > 0:
        return max(1, int(round(seconds / system.dt)))
    raise ValueError("a drive needs drive_seconds > 0 or drive_steps > 0")


class Leg:
    """One leg of a drive: ``candidate`` from ``start`` (d,) for at most ``steps`` steps.

    :meth:`add` takes every state the controller handled with its command (None: none)
    from the start's message on; the leg is complete after ``steps`` steps or, on an
    episodic task, at the first terminal state (the episode's end)."""

    def __init__(self, system: System, candidate: Candidate, steps: int, start: np.ndarray):
        self.system, self.candidate, self.steps = system, candidate, int(steps)
        self.start = np.asarray(start, dtype=float).ravel()
        # the start as the controller sees it through the view (derived variables too)
        self.seen_start = state_from_joints(system, *joint_view(system, self.start, 0.0))
        self.states: list[np.ndarray] = []
        self.actions: list[float] = []
        self.efforts: list[float] = []
        self.stamp = None
        self.terminated = False
        self.deadlines = Deadlines(system.dt)
        self.refusals = Refusals()

    @property
    def complete(self) -> bool:
        return self.terminated or len(self.states) > self.steps

    def add(
        self,
        state: np.ndarray,
        action: float | None,
        effort: float,
        stamp: object,
        latency: float | None = None,
        refused: str | None = None,
    ) -> bool:
        """Record one handled state; True once the leg is complete (its last state in)."""
        if self.complete:
            return True
        if not self.states:
            if not np.array_equal(state, self.seen_start):
                return False  # a state from before the reset
            self.stamp = stamp
        self.states.append(np.asarray(state, dtype=float))
        self.efforts.append(float(effort))
        if refused is not None:
            self.refusals.add(refused)
        ended = (
            self.system.episodic and len(self.states) > 1 and self.system.terminal(state[None])[0]
        )
        if len(self.states) > self.steps or ended:
            self.terminated = bool(ended)
            return True
        self.actions.append(np.nan if action is None else float(action))
        if latency is not None:
            self.deadlines.add(latency)
        return False

    def report(self) -> dict:
        """The leg's JSON: its summary, start, states, actions, counts and latencies."""
        actions = np.array(self.actions)
        states = np.array(self.states)
        summary = closed_loop_summary(self.system, states, actions)
        efforts = np.array(self.efforts[1:])
        return {
            **summary,
            "policy": self.candidate.name,
            "score": self.candidate.score,
            "seconds": summary["steps"] * self.system.dt,
            "planned_steps": self.steps,
            "episode_end": (
                "terminal" if self.terminated else "truncated" if self.system.episodic else None
            ),
            "start": self.start.tolist(),
            "start_stamp": list(self.stamp),
            "not_commanded": int(np.isnan(actions).sum()),
            # the plant applied a command other than the policy's for the state before (a
            # command that came after the plant's step: it stepped with the previous one)
            "applied_late": int(np.sum((efforts != actions) & ~np.isnan(actions))),
            "refused": dict(self.refusals.by_reason),
            "states": states.tolist(),
            "actions": actions.tolist(),
            **self.deadlines.summary(),
        }


class Drive:
    """A drive's plan: its legs' candidates, one after the other, each ``steps`` long
    from the same start; :attr:`leg` is the one under way, :attr:`reports` the ones done."""

    def __init__(self, system: System, candidates: Sequence[Candidate], steps: int):
        if not candidates:
            raise ValueError("a drive needs at least one policy")
        self.system, self.candidates, self.steps = system, list(candidates), int(steps)
        self.leg: Leg | None = None
        self.reports: list[dict] = []

    @property
    def finished(self) -> bool:
        return self.leg is None and len(self.reports) == len(self.candidates)

    def begin_leg(self, start: np.ndarray) -> Leg:
        """The next leg, from ``start`` (d,), the simulator's reset state."""
        if self.leg is not None or self.finished:
            raise ValueError("begin_leg: a leg is under way or the drive is finished")
        self.leg = Leg(self.system, self.candidates[len(self.reports)], self.steps, start)
        return self.leg

    def end_leg(self) -> dict:
        """Close the complete leg under way; its report."""
        if self.leg is None or not self.leg.complete:
            raise ValueError("end_leg: no complete leg under way")
        report, self.leg = self.leg.report(), None
        self.reports.append(report)
        return report

    def report(self, **extra: Any) -> dict:
        """The drive's JSON: the last leg's summary on top, every leg under ``legs``."""
        last = {k: v for k, v in self.reports[-1].items() if k not in ("states", "actions")}
        refused = {r: sum(leg["refused"][r] for leg in self.reports) for r in REFUSALS}
        return {**extra, **last, "legs": self.reports, "refused_total": refused}


__all__ = [
    "Candidate",
    "Deadlines",
    "Drive",
    "Leg",
    "Phase",
    "REFUSALS",
    "Refusals",
    "leg_steps",
    "policy_problem",
    "reset_start",
    "PolicySwitch",
    "act",
    "check_box",
    "closed_loop_summary",
    "goal_region",
    "joint_view",
    "state_from_joints",
]
