"""The transferred policy pi_tr (Algorithm 3, Section 5.1).

For each of m random target states s2: s1 = chi(s2), a1 = pi1*(s1), s1' = P1(s1, a1);
for every a2 in A2 the target successor s2' = P2(s2, a2) is mapped back, chi(s2'), and
the a2 whose mapped successor is closest to s1' is kept if that distance is <= beta2.
pi_tr is an LWR fitted on the kept (s2, a2) pairs whose output is snapped to the
nearest action of A2 (the paper fits pi_tr by LWR; snapping makes it a valid policy).
Distances are in source-state units with angles wrapped.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ._validation import as_batch, check_fitted, positive, positive_int
from .config import TransferConfig
from .lwr import LocallyWeightedRegression

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from .inter_state_mapping import InterStateMapping
    from .policies import Policy
    from .state_space import StateSpace
    from .systems import System


class TransferredPolicy:
    """pi_tr: S2 -> A2, an estimator.

    Parameters
    ----------
    beta2 : float > 0, largest accepted successor distance (paper: 1.5).
    n_neighbors, bandwidth, ridge : hyper-parameters of the LWR representing pi_tr.
    n_jobs : KD-tree query threads of ``predict`` (-1: all cores); no effect on results.

    Attributes (after ``fit``)
    --------------------------
    states_, actions_ : the collected training pairs (k, d2), (k,).
    accepted_fraction_ : share of the m states kept.
    distances_ : (m,) best successor distance of every state.
    """

    def __init__(
        self,
        beta2: float = TransferConfig.beta2,
        n_neighbors: int = TransferConfig.n_neighbors,
        bandwidth: float | None = None,
        ridge: float = 1e-6,
        n_jobs: int = 1,
    ):
        self.beta2 = positive("beta2", beta2)
        self.n_neighbors = positive_int("n_neighbors", n_neighbors)
        self.bandwidth, self.ridge, self.n_jobs = bandwidth, ridge, n_jobs
        LocallyWeightedRegression(n_neighbors, bandwidth, ridge, n_jobs=n_jobs)  # validates early
        self.lwr_ = None

    def fit(
        self,
        chi: InterStateMapping,
        source_policy: Policy,
        source_system: System,
        target_system: System,
        states: ArrayLike,
    ) -> TransferredPolicy:
        """Run Algorithm 3 on m target ``states`` (m, d2) and fit pi_tr; returns self.

        chi : fitted InterStateMapping (or any object with predict(S2) -> S1).
        source_policy : pi1*, an object with predict(S1) -> A1 values.
        source_system, target_system : the models P1 and P2.
        """
        # lines 2-15 of Algorithm 3: the (s2, a2) pairs, their distances, the accept mask
        S2 = as_batch("states", states, target_system.state_dim)
        S1 = chi.predict(S2)
        S1_next = source_system.step(S1, source_policy.predict(S1))
        succ2 = target_system.successors(S2)  # (A2, m, d2)
        A2, m = succ2.shape[0], S2.shape[0]
        mapped = chi.predict(succ2.reshape(A2 * m, -1)).reshape(A2, m, -1)
        diff = source_system.space().difference(mapped, S1_next[None])
        dist = np.linalg.norm(diff, axis=2)  # (A2, m)
        best = np.argmin(dist, axis=0)
        d_best = dist[best, np.arange(m)]
        a2, keep = target_system.actions[best], d_best <= self.beta2
        self.distances_ = d_best
        self.accepted_fraction_ = float(keep.mean())
        if not keep.any():
            raise ValueError(
                f"beta2: no target state has a successor within beta2={self.beta2:g} of the "
                f"source policy's successor (closest {d_best.min():.3g}); raise beta2"
            )
        self.fit_pairs(S2[keep], a2[keep], target_system.actions, target_system.space())
        return self

    def fit_pairs(
        self,
        states: ArrayLike,
        actions: ArrayLike,
        action_set: ArrayLike,
        space: StateSpace | None = None,
    ) -> TransferredPolicy:
        """Fit pi_tr directly from collected (s2, a2) pairs (e.g. received over ROS).

        ``space`` (the target's StateSpace), if given, makes the LWR see angles as
        (cos, sin), so neighbours are found across the +-pi seam."""
        S = as_batch("states", states)
        a = np.asarray(actions, dtype=np.float64).ravel()
        if a.shape[0] != S.shape[0]:
            raise ValueError(
                f"actions: expected {S.shape[0]} values to match states, got {a.shape[0]}"
            )
        self.action_set_ = np.sort(np.asarray(action_set, dtype=np.float64))
        if not np.all(np.isin(a, self.action_set_)):
            raise ValueError(
                f"actions: every value must be in the action set {self.action_set_.tolist()}"
            )
        self.states_, self.actions_, self.space_ = S, a, space
        self.lwr_ = LocallyWeightedRegression(
            self.n_neighbors, self.bandwidth, self.ridge, n_jobs=self.n_jobs
        ).fit(self._inputs(S), a)
        return self

    def set_n_jobs(self, n_jobs: int) -> TransferredPolicy:
        """KD-tree query threads of ``predict`` from now on (-1: all cores), e.g. for a
        policy rebuilt from a message; the actions do not depend on it.  Returns self."""
        LocallyWeightedRegression(self.n_neighbors, n_jobs=n_jobs)  # validates n_jobs
        self.n_jobs = int(n_jobs)
        if getattr(self, "lwr_", None) is not None:
            self.lwr_.n_jobs = self.n_jobs
        return self

    def _inputs(self, S):
        return S if self.space_ is None or not self.space_.angle_names else self.space_.embed(S)

    def predict(self, states: ArrayLike) -> np.ndarray:
        """Actions in A2 for target states (n, d2): (n,)."""
        check_fitted(self, "lwr_", "TransferredPolicy")
        S = as_batch("states", states, self.states_.shape[1], allow_empty=True)
        if S.shape[0] == 0:
            return np.empty(0)
        raw = self.lwr_.predict(self._inputs(S))
        A = self.action_set_
        # A is sorted, so the nearest action is one of the two around searchsorted's slot
        hi = (
            np.clip(np.searchsorted(A, raw), 1, A.size - 1)
            if A.size > 1
            else np.zeros(raw.shape, int)
        )
        lo = np.maximum(hi - 1, 0)
        pick = np.where(np.abs(raw - A[lo]) <= np.abs(A[hi] - raw), lo, hi)
        return A[pick]
