"""Evaluating a policy: rewards of roll-outs from random start states, CIs over seeds.

Two metrics are reported (see README, "Metrics"):

``final_reward``  R(s_H), the reward of the state reached after H control steps,
                  averaged over the start states — what Table 1's near-maximal values
                  suggest the paper reports (paper notes, item 1).
``mean_reward``   the per-step reward averaged over the H steps s_1..s_H and the starts.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import stats

from ._validation import as_batch, positive_int
from .policies import NoiseReplay, rollout

if TYPE_CHECKING:
    from collections.abc import Iterable, Sequence

    from numpy.typing import ArrayLike

    from .policies import Policy
    from .systems import System


def evaluate_policy(
    system: System,
    policy: Policy,
    starts: ArrayLike,
    horizon: int,
    rng: np.random.Generator | None = None,
) -> dict[str, Any]:
    """Roll ``policy`` out on ``system`` from ``starts`` (n, d) for ``horizon`` steps.

    ``rng`` draws the process noise of a noisy system (needed then, unused otherwise);
    the same seed for every policy compared gives them the same noise (paired runs).
    Returns a dict with ``final_reward`` and ``mean_reward`` (floats) and the
    per-start arrays ``final_rewards`` (n,) and ``mean_rewards`` (n,).
    """
    starts = as_batch("starts", starts, system.state_dim)
    horizon = positive_int("horizon", horizon)
    states, _ = rollout(system, policy, starts, horizon, rng=rng)
    r = system.reward(states[1:].reshape(-1, system.state_dim)).reshape(horizon, -1)
    return {
        "final_reward": float(r[-1].mean()),
        "mean_reward": float(r.mean()),
        "final_rewards": r[-1],
        "mean_rewards": r.mean(axis=0),
    }


def confidence_interval(values: ArrayLike, level: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of the Student-t confidence interval of ``values`` (k,)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise ValueError("values: empty; at least one value is needed")
    if not np.all(np.isfinite(v)):
        raise ValueError("values: contains NaN/inf")
    if v.size == 1:
        return float(v[0]), float("nan")
    half = stats.t.ppf(0.5 + level / 2, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size)
    return float(v.mean()), float(half)


class Monitor:
    """Fixed states on which Algorithm 4 watches its greedy policy after every round.

    ``monitor(policy)`` rolls ``policy`` out from ``states`` (n, d) for ``horizon`` steps
    and returns (the final-state reward averaged over the states, the actions (n,) taken
    at the states themselves): the first is the learning curve, the second what the
    policy test compares between rounds.

    On a noisy system ``rng`` (needed then) draws one noise seed at construction and
    every call replays that noise realisation, so that rounds are compared on the same
    noise (common random numbers); without noise ``rng`` is not touched.
    """

    def __init__(
        self,
        system: System,
        states: ArrayLike,
        horizon: int,
        rng: np.random.Generator | None = None,
    ):
        self.system = system
        self.states = as_batch("states", states, system.state_dim)
        self.horizon = positive_int("horizon", horizon)
        self._noise = NoiseReplay(system, rng)

    def __call__(self, policy: Policy) -> tuple[float, np.ndarray]:
        states, actions = rollout(
            self.system, policy, self.states, self.horizon, rng=self._noise()
        )
        return float(self.system.reward(states[-1]).mean()), actions[0]


NEAR_OPTIMAL_FRACTION = 0.95


def near_optimal_reference(curves: Iterable[Sequence[float]]) -> float:
    """R*: the best monitor reward in any round of any of ``curves`` (per-round monitor
    rewards of Algorithm 4 runs of one experiment, seed and sample count: every arm)."""
    return max(max(c) for c in curves)


def time_to_near_optimal(
    rewards: ArrayLike,
    seconds: ArrayLike,
    reference: float,
    fraction: float = NEAR_OPTIMAL_FRACTION,
) -> tuple[int | None, float | None]:
    """(rounds, seconds) of the first round whose monitor reward (``rewards``, one per
    round) is at least ``fraction * reference``, or (None, None) if none is (or
    ``reference`` <= 0, where no fraction of it means near-optimal)."""
    if reference > 0:
        for k, (r, t) in enumerate(zip(rewards, seconds), 1):
            if r >= fraction * reference:
                return k, t
    return None, None
