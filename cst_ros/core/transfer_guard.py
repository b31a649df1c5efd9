"""A guard against negative transfer: does pi_tr beat the random prior on the target?

Before Algorithm 4 is seeded from pi_tr, both pi_tr and the no-transfer prior (uniformly
random actions) are rolled out on the target's model from the same ``n_starts`` random
start states for ``horizon`` control steps.  The score is the one-sided lower
``confidence`` bound (Student-t over the start states, paired) of the difference of their
per-step mean rewards, divided by the span of the rewards seen (max - min over both
roll-outs), so it is unit-free and at most 1 (with few start states the lower bound can
fall below -1):

    score = (mean(d) - t_{conf, m-1} sd(d) / sqrt(m)) / span,   d_i = r_tr,i - r_prior,i

Transfer is accepted when ``score > threshold`` (default 0: pi_tr is better than random
with the stated confidence); otherwise Algorithm 4 starts from the no-transfer prior.

Why a lower bound and not the mean difference: on the mass task the reward is sparse (+-10
at the goal, nearly always -10 under a random policy), and a pi_tr from a wrong subspace
differs from random by noise of either sign (held-out seeds 100-109: mean differences
-0.06 .. +0.02 reward units, right subspace +0.2 .. +4.9); the bound keeps that noise from
being read as a gain.  Cost: 2 m H model steps and m H queries of pi_tr.  On a system
with process noise the roll-outs are sampled (the same noise for both policies).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ._validation import check_fitted, in_unit_interval, positive_int
from .evaluation import step_rewards, t_quantile
from .policies import NoiseReplay, rollout

if TYPE_CHECKING:
    from .policies import Policy
    from .systems import System


class NegativeTransferGuard:
    """Accept or refuse pi_tr as Algorithm 4's prior, from roll-outs on the target model.

    Parameters
    ----------
    n_starts : int, random target start states m of the paired roll-outs.
    horizon : int, control steps H of each roll-out.
    threshold : float in [-1, 1], the score above which transfer is accepted.
    confidence : float in (0, 1), level of the one-sided lower bound.

    Attributes (after ``fit``)
    --------------------------
    score_ : float, the unit-free lower bound above.
    accepted_ : bool, ``score_ > threshold``.
    pi_tr_reward_, prior_reward_ : mean per-step rewards of the two roll-outs.
    difference_, difference_lower_ : mean paired difference and its lower bound [reward].
    reward_span_ : max - min reward seen [reward units].
    seconds_ : wall time of ``fit``.
    """

    def __init__(
        self,
        n_starts: int = 200,
        horizon: int = 50,
        threshold: float = 0.0,
        confidence: float = 0.95,
    ):
        self.n_starts = positive_int("n_starts", n_starts, minimum=2)
        self.horizon = positive_int("horizon", horizon)
        try:
            threshold = float(threshold)
        except (TypeError, ValueError):
            raise ValueError(
                f"threshold: expected a number in [-1, 1], got {threshold!r}"
            ) from None
        if not -1.0 <= threshold <= 1.0:
            raise ValueError(f"threshold: expected a value in [-1, 1], got {threshold}")
        self.threshold = threshold
        self.confidence = in_unit_interval("confidence", confidence)
        self.score_ = None

    def fit(
        self, system: System, pi_tr: Policy, prior: Policy, rng: np.random.Generator
    ) -> NegativeTransferGuard:
        """Roll ``pi_tr`` and ``prior`` out on ``system`` from m states drawn with ``rng``.

        ``prior`` should be the no-transfer prior's kind of policy with its own generator
        (drawing from the arm's own prior would change that arm's samples).
        """
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng: expected a numpy Generator, got {type(rng).__name__}")
        for name, obj, attrs in (
            ("system", system, ("sample_start_states", "step", "state_dim")),
            ("pi_tr", pi_tr, ("predict",)),
            ("prior", prior, ("predict",)),
        ):
            missing = [a for a in attrs if not hasattr(obj, a)]
            if missing:
                raise ValueError(f"{name}: {type(obj).__name__} has no {', '.join(missing)}")
        t0 = time.perf_counter()
        # the task's own start states (the box for the paper's systems)
        starts = system.sample_start_states(rng, self.n_starts)
        noise = NoiseReplay(system, rng)  # both policies on the same noise (paired)
        per_start, lo, hi = [], np.inf, -np.inf
        for policy in (pi_tr, prior):
            states, actions = rollout(system, policy, starts, self.horizon, rng=noise())
            r = step_rewards(system, states, actions)
            if not np.all(np.isfinite(r)):
                raise ValueError("system: the roll-outs gave non-finite rewards")
            per_start.append(r.mean(axis=0))
            lo, hi = min(lo, float(r.min())), max(hi, float(r.max()))
        d = per_start[0] - per_start[1]
        m = d.size
        sd = float(d.std(ddof=1))
        self.difference_ = float(d.mean())
        self.difference_lower_ = self.difference_ - float(
            t_quantile(self.confidence, m - 1) * sd / np.sqrt(m)
        )
        self.reward_span_ = hi - lo
        # a constant reward tells nothing apart: the score is 0, which refuses at threshold 0
        self.score_ = self.difference_lower_ / self.reward_span_ if self.reward_span_ > 0 else 0.0
        self.accepted_ = bool(self.score_ > self.threshold)
        self.pi_tr_reward_ = float(per_start[0].mean())
        self.prior_reward_ = float(per_start[1].mean())
        self.seconds_ = time.perf_counter() - t0
        return self

    def diagnostics(self) -> dict[str, Any]:
        """The verdict and what it rests on, as a JSON-able dict."""
        check_fitted(self, "score_", "NegativeTransferGuard")
        return {
            "guard_accepted": self.accepted_,
            "guard_score": self.score_,
            "guard_threshold": self.threshold,
            "guard_confidence": self.confidence,
            "guard_n_starts": self.n_starts,
            "guard_horizon": self.horizon,
            "guard_pi_tr_reward": self.pi_tr_reward_,
            "guard_prior_reward": self.prior_reward_,
            "guard_difference": self.difference_,
            "guard_difference_lower": self.difference_lower_,
            "guard_reward_span": self.reward_span_,
            "guard_seconds": self.seconds_,
        }

    def describe(self) -> str:
        """One log line: the verdict, the score and the threshold."""
        check_fitted(self, "score_", "NegativeTransferGuard")
        verdict = "accepted" if self.accepted_ else "refused: Algorithm 4 starts from random"
        return (
            f"transfer {verdict} (guard score {self.score_:+.4f} vs threshold "
            f"{self.threshold:+.4f}; mean reward pi_tr {self.pi_tr_reward_:.3f}, random "
            f"{self.prior_reward_:.3f} over {self.n_starts} starts x {self.horizon} steps)"
        )
