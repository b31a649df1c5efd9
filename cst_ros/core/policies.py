"""Policies (states -> action values) and roll-outs that sample states by following one.

A policy is any object with ``predict(states (n, d)) -> actions (n,)`` returning values
from the system's action set.  ``GreedyPolicy`` is pi(s) = argmax_a Psi^T Phi(P(s, a))
(Algorithm 4, lines 10 and 12); on a task with a transition reward r(s, a, s') or
terminal states it is argmax_a r(s, a, s') + gamma V(s') with no value after a terminal
s' (the paper's form is the special case where r = R(s) is the same for every action).
A roll-out on a task with terminal states stops each start at its first terminal state:
the state stays, no action is taken (NaN) and no reward is counted after it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import numpy as np

from ._validation import as_batch, positive_int

if TYPE_CHECKING:
    from collections.abc import Callable

    from numpy.typing import ArrayLike

    from .features import FeatureMap
    from .systems import System


class Policy(Protocol):
    """What the algorithms need of a policy: actions (n,) in A for states (n, d)."""

    def predict(self, states: ArrayLike) -> np.ndarray: ...


class RandomPolicy:
    """Uniformly random actions: the no-transfer prior of Algorithm 4."""

    def __init__(self, actions: ArrayLike, seed: int = 0):
        self.actions = np.asarray(actions, dtype=np.float64)
        self.rng = np.random.default_rng(seed)

    def predict(self, states: ArrayLike) -> np.ndarray:
        s = as_batch("states", states)
        return self.actions[self.rng.integers(self.actions.size, size=s.shape[0])]


def paper_form(system: System) -> bool:
    """Whether a task has the paper's form: a reward R(s) of the state alone and no
    terminal states.  The algorithms then keep the paper's expressions as they were (bit
    for bit); duck-typed systems without the attributes have it."""
    return getattr(system, "state_reward", True) and not getattr(system, "episodic", False)


def successor_rewards(
    system: System, states: np.ndarray, successors: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """r(s, a, s'_a) and whether s'_a is not terminal, for states (n, d) and their
    successors for every action (A, n, d): two (A, n) arrays (float, bool)."""
    A, n, d = successors.shape
    flat = successors.reshape(A * n, d)
    R = system.transition_reward(np.tile(states, (A, 1)), np.repeat(system.actions, n), flat)
    if system.episodic:
        alive = ~np.asarray(system.terminal(flat), dtype=bool)
    else:
        alive = np.ones(A * n, dtype=bool)
    return np.asarray(R, dtype=np.float64).reshape(A, n), alive.reshape(A, n)


class GreedyPolicy:
    """pi(s) = argmax_a V(P(s, a)) with V(s) = psi^T Phi(s), ties to the first action.

    ``gamma`` (the discount) is needed on a task with a transition reward or terminal
    states, where pi(s) = argmax_a r(s, a, s') + gamma V(s'), V = 0 after a terminal s'.
    """

    def __init__(
        self, system: System, features: FeatureMap, psi: ArrayLike, gamma: float | None = None
    ):
        self.system = system
        self.features = features
        self.psi = np.asarray(psi, dtype=np.float64)
        if self.psi.shape != (features.n_features,):
            raise ValueError(f"psi: expected shape ({features.n_features},), got {self.psi.shape}")
        self.gamma = None
        if not paper_form(system):
            if gamma is None:
                raise ValueError(
                    f"gamma: {system.kind} has a transition reward or terminal states; the "
                    f"greedy policy needs the discount to weigh them against V"
                )
            self.gamma = float(gamma)

    def value(self, states: ArrayLike) -> np.ndarray:
        return self.features(states) @ self.psi

    def step(
        self, states: ArrayLike, features_out: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Greedy action, its successor and all successors: ((n,), (n, d), (A, n, d)).

        ``features_out``, an (A, n, p) array, receives Phi of the successors (so that a
        caller that needs them too does not compute them twice).
        """
        succ = self.system.successors(states)
        phi = self.features(succ)
        if features_out is not None:
            features_out[...] = phi
        values = phi @ self.psi
        if self.gamma is not None:
            R, alive = successor_rewards(self.system, np.asarray(states, dtype=float), succ)
            values = R + self.gamma * np.where(alive, values, 0.0)
        best = np.argmax(values, axis=0)
        nxt = succ[best, np.arange(succ.shape[1])]
        return self.system.actions[best], nxt, succ

    def predict(self, states: ArrayLike) -> np.ndarray:
        return self.step(states)[0]


def greedy_delegate(system: System, policy: Policy, steps: int) -> Callable | None:
    """``system.rollout_greedy`` where ``system`` may roll ``policy`` out itself: a system
    that holds its model elsewhere (the graph's simulator) rolls a greedy policy on it
    out there, in one call, if it is noise-free (the noise is drawn by the caller)."""
    delegate = getattr(system, "rollout_greedy", None)
    if (
        delegate is None
        or steps <= 0
        or getattr(system, "noisy", False)
        or not hasattr(policy, "step")
        or getattr(policy, "system", None) is not system
    ):
        return None
    return delegate


def rollout(
    system: System,
    policy: Policy,
    starts: ArrayLike,
    steps: int,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Follow ``policy`` from ``starts`` (n, d) for ``steps`` steps on ``system``.

    A greedy policy whose own model is ``system`` gives its chosen successor directly;
    any other policy (a greedy one planning on another model, e.g. a learned one) acts
    and ``system`` steps.  With process noise every step is sampled
    (``system.add_noise``, one (k, c) draw of ``rng`` per step for the k starts still
    going; ``rng`` is then needed).  On a task with terminal states a start ends at its
    first terminal state: it stays there and its later actions are NaN (only the starts
    still going are stepped).  A noise-free system with a ``rollout_greedy(policy,
    starts, steps)`` method may roll its own greedy policies out (the node graph's
    simulator: one request, the same result); it returns None where it cannot.

    Returns
    -------
    states : (steps + 1, n, d) array, states[0] = starts.
    actions : (steps, n) array.
    """
    s = as_batch("starts", starts, system.state_dim)
    steps = positive_int("steps", steps, minimum=0)
    noisy = bool(getattr(system, "noisy", False))  # duck-typed systems: no noise
    states = np.empty((steps + 1,) + s.shape)
    actions = np.empty((steps, s.shape[0]))
    states[0] = s
    greedy = hasattr(policy, "step") and getattr(policy, "system", None) is system
    delegate = greedy_delegate(system, policy, steps)
    if delegate is not None:
        out = delegate(policy, s, steps)
        if out is not None:
            return out

    def act(x):
        if greedy:
            a, nxt, _ = policy.step(x)
        else:
            a = policy.predict(x)
            nxt = system.step(x, a)
        return a, (system.add_noise(nxt, rng) if noisy else nxt)

    if not getattr(system, "episodic", False):
        for t in range(steps):
            actions[t], states[t + 1] = act(states[t])
        return states, actions
    going = np.flatnonzero(~system.terminal(s))
    actions[:] = np.nan
    for t in range(steps):
        states[t + 1] = states[t]
        if going.size == 0:
            continue
        actions[t, going], states[t + 1, going] = act(states[t, going])
        going = going[~system.terminal(states[t + 1, going])]
    return states, actions


def greedy_rollout_successors(
    policy: GreedyPolicy, starts: ArrayLike, steps: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A noise-free greedy roll-out that keeps the successors of every visited state.

    What Algorithm 4's re-sampling steps (``FittedValueIterationTransfer``: the fit needs
    Phi of every successor of every visited state, the last one's too), for a system that
    holds its model elsewhere to run in one call where the model is (the graph's
    simulator): every step is ``policy.step`` on the batch of starts, as there.

    Returns
    -------
    states : (steps + 1, n, d) array, states[0] = starts.
    actions : (steps, n) array.
    successors : (steps + 1, A, n, d) array, P(states[t], a) for every action a.
    """
    s = as_batch("starts", starts, policy.system.state_dim)
    steps = positive_int("steps", steps, minimum=0)
    n, d, A = s.shape[0], s.shape[1], policy.system.n_actions
    states, actions = np.empty((steps + 1, n, d)), np.empty((steps, n))
    successors = np.empty((steps + 1, A, n, d))
    states[0] = s
    for t in range(steps + 1):
        a, nxt, successors[t] = policy.step(states[t])
        if t < steps:
            actions[t], states[t + 1] = a, nxt
    return states, actions, successors


class NoiseReplay:
    """One process-noise realisation of ``system``, replayed: every call gives a fresh
    Generator on the same noise (common random numbers: runs compared on one noise).

    One seed is drawn from ``rng`` (named ``name`` in errors) if ``system`` is noisy;
    without noise ``rng`` is not touched (may be None) and calls give None.
    """

    def __init__(self, system: System, rng: np.random.Generator | None, name: str = "rng"):
        self.seed = None
        if getattr(system, "noisy", False):  # duck-typed systems: no noise
            if not isinstance(rng, np.random.Generator):
                raise ValueError(
                    f"{name}: {system.kind} has process noise; a numpy Generator is needed "
                    f"to sample it, got {type(rng).__name__}"
                )
            self.seed = int(rng.integers(2**63))

    def __call__(self) -> np.random.Generator | None:
        return None if self.seed is None else np.random.default_rng(self.seed)


def sample_by_policy(
    system: System,
    policy: Policy,
    n_samples: int,
    rollout_length: int,
    rng: np.random.Generator | None = None,
    starts: ArrayLike | None = None,
    noise_rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """f = ``n_samples`` states visited by ``policy`` from random start states.

    ceil(f / L) start states are drawn uniformly from the system's box (or given as
    ``starts``) and each is followed for L = ``rollout_length`` states (start included).
    ``noise_rng`` draws the process noise of a noisy system (unused without noise).

    Returns
    -------
    samples : (f, d) array.
    starts : (ceil(f / L), d) array, the start states used.
    """
    f = positive_int("n_samples", n_samples)
    L = positive_int("rollout_length", rollout_length)
    if starts is None:
        starts = system.sample_states(rng, -(-f // L))
    states, _ = rollout(system, policy, starts, L - 1, rng=noise_rng)
    return states.transpose(1, 0, 2).reshape(-1, system.state_dim)[:f], starts
