"""Evaluating a policy: rewards of roll-outs from random start states, CIs over seeds.

The metrics (docs/decisions.md, "Reward reported"), each averaged over the start states, from the H
per-step rewards r_1..r_H of a roll-out — for the paper's tasks R(s_1)..R(s_H) of the
states reached, for a task with a transition reward r(s_{t-1}, a_{t-1}, s_t), 0 after a
terminal state:

``final_reward``       r_H: for the paper's tasks R(s_H), the reward of the state reached
                       after H control steps — what Table 1's near-maximal values suggest
                       the paper reports (paper notes, item 1).
``mean_reward``        the per-step reward averaged over the H steps.
``return``             the sum of the H rewards (undiscounted): gymnasium's episode return.
``discounted_return``  sum_t gamma^(t-1) r_t (with ``gamma``), next to the return.

A task's ``score_metric`` names the one reported first (``score``): final_reward for
the paper's tasks, return for gymnasium's.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ._validation import as_batch, positive_int
from .policies import NoiseReplay, greedy_delegate, paper_form, rollout

# how a score metric is named in tables and plots
METRIC_LABEL = {
    "final_reward": "final-state reward",
    "mean_reward": "mean per-step reward",
    "return": "episode return",
}

if TYPE_CHECKING:
    from collections.abc import Iterable, Sequence

    from numpy.typing import ArrayLike

    from .policies import Policy
    from .systems import System


def step_rewards(system: System, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """The per-step rewards (H, n) of a roll-out's states (H + 1, n, d) and actions (H, n)
    (``policies.rollout``): R(s_t) of the states reached for a task of the paper's form,
    else r(s_{t-1}, a_{t-1}, s_t) of the steps taken, 0 once a start has ended."""
    H, n, d = actions.shape[0], states.shape[1], system.state_dim
    if paper_form(system):
        return system.reward(states[1:].reshape(-1, d)).reshape(H, n)
    s, nxt = states[:-1].reshape(-1, d), states[1:].reshape(-1, d)
    taken = ~np.isnan(actions.ravel())  # NaN: the start had ended (rollout)
    r = np.zeros(H * n)
    if taken.any():
        r[taken] = system.transition_reward(s[taken], actions.ravel()[taken], nxt[taken])
    return r.reshape(H, n)


def rollout_rewards(
    system: System,
    policy: Policy,
    starts: np.ndarray,
    steps: int,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The per-step rewards (steps, n) of ``policy``'s roll-out from ``starts`` (n, d)
    and its actions at the starts (n,): ``step_rewards`` of ``policies.rollout``, what
    evaluations and the monitor keep of a roll-out.  A system that rolls greedy policies
    out itself (``rollout_greedy``, the graph's simulator) returns just these."""
    starts = as_batch("starts", starts, system.state_dim)
    delegate = greedy_delegate(system, policy, steps)
    if delegate is not None:
        out = delegate(policy, starts, steps, rewards=True)
        if out is not None:
            return out
    states, actions = rollout(system, policy, starts, steps, rng=rng)
    return step_rewards(system, states, actions), actions[0]


def evaluate_policy(
    system: System,
    policy: Policy,
    starts: ArrayLike,
    horizon: int,
    rng: np.random.Generator | None = None,
    gamma: float | None = None,
) -> dict[str, Any]:
    """Roll ``policy`` out on ``system`` from ``starts`` (n, d) for ``horizon`` steps.

    ``rng`` draws the process noise of a noisy system (needed then, unused otherwise);
    the same seed for every policy compared gives them the same noise (paired).
    ``gamma``, if given, adds the discounted return.
    Returns a dict with ``final_reward``, ``mean_reward``, ``return`` (floats; see the
    module), ``score`` (the task's ``score_metric``), the per-start arrays
    ``final_rewards``, ``mean_rewards`` and ``returns`` (n,), and with ``gamma``
    ``discounted_return``.
    """
    starts = as_batch("starts", starts, system.state_dim)
    horizon = positive_int("horizon", horizon)
    r, _ = rollout_rewards(system, policy, starts, horizon, rng=rng)
    returns = r.sum(axis=0)
    out = {
        "final_reward": float(r[-1].mean()),
        "mean_reward": float(r.mean()),
        "return": float(returns.mean()),
        "final_rewards": r[-1],
        "mean_rewards": r.mean(axis=0),
        "returns": returns,
    }
    if gamma is not None:
        out["discounted_return"] = float((float(gamma) ** np.arange(horizon) @ r).mean())
    out["score"] = float(_per_start(r, getattr(system, "score_metric", "final_reward")).mean())
    return out


def _per_start(r, metric):
    """The per-start values (n,) of a score metric from per-step rewards r (H, n)."""
    if metric == "final_reward":
        return r[-1]
    return r.mean(axis=0) if metric == "mean_reward" else r.sum(axis=0)


def confidence_interval(values: ArrayLike, level: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of the Student-t confidence interval of ``values`` (k,)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise ValueError("values: empty; at least one value is needed")
    if not np.all(np.isfinite(v)):
        raise ValueError("values: contains NaN/inf")
    if v.size == 1:
        return float(v[0]), float("nan")
    half = t_quantile(0.5 + level / 2, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size)
    return float(v.mean()), float(half)


def t_quantile(p: float, df: int) -> float:
    """The p-quantile of Student's t with ``df`` degrees of freedom (``scipy.stats.t.ppf``,
    the same value: scipy computes it with this function)."""
    # scipy.special, not scipy.stats: importing stats costs 0.8 s (special 0.27 s) of
    # every process that needs one interval (a grid worker, a node with the guard)
    from scipy.special import stdtrit

    return float(stdtrit(df, p))


class Monitor:
    """Fixed states on which Algorithm 4 watches its greedy policy after every round.

    ``monitor(policy)`` rolls ``policy`` out from ``states`` (n, d) for ``horizon`` steps
    and returns (the task's score averaged over the states — the final-state reward for
    the paper's tasks —, the actions (n,) taken at the states themselves): the first is
    the learning curve, the second what the policy test compares between rounds.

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
        r, first = rollout_rewards(
            self.system, policy, self.states, self.horizon, rng=self._noise()
        )
        metric = getattr(self.system, "score_metric", "final_reward")
        return float(_per_start(r, metric).mean()), first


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
