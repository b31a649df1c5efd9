"""The inter-state mapping chi: S2 -> S1 learned through a common subspace (Algorithm 2).

Transitions <s, s'> of both tasks are projected into the common subspace S_c (f1, f2:
picking the named variables).  Every target pattern <s_c2, s_c2'> is matched to its
nearest source pattern <s_c1, s_c1'> with a KD-tree; matches farther than beta1 are
ignored (Section 4.1).  Each accepted match pairs the full target state with every
source state whose projection equals the matched one ("all combinations", lines
10-12; with continuous samples that is usually exactly one), and the same for the
successors.  chi is then fitted by LWR on those pairs (line 15).

Distances are in the units of the subspace variables (paper: beta1 = 0.9), unless
``scale_subspace`` divides every pattern column by its standard deviation first.
Angles enter patterns as (cos, sin), so a distance across the +-pi seam stays small and
is, for small differences, the angle difference in radians.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ._validation import as_batch, check_fitted, positive, positive_int
from .common_subspace import pairing_problem
from .config import MappingConfig
from .lwr import LocallyWeightedRegression
from .state_space import StateSpace

if TYPE_CHECKING:
    from numpy.typing import ArrayLike


def project_patterns(space: StateSpace, states: ArrayLike, next_states: ArrayLike) -> np.ndarray:
    """f(<s, s'>): the common-subspace pattern <s_c, s_c'> of each transition, (n, 2 d_c')."""
    return np.concatenate(
        [space.embed(states, space.subspace), space.embed(next_states, space.subspace)], axis=1
    )


class InterStateMapping:
    """chi: S2 -> S1 (Algorithm 2), an estimator.

    Parameters
    ----------
    source_space, target_space : StateSpace of S1 and S2 with equal-length subspaces.
    beta1 : float > 0, largest accepted pattern distance (paper: 0.9).
    scale_subspace : bool, divide pattern columns by their pooled standard deviation
        before measuring distances (then beta1 is in standard deviations).
    use_successors : bool, train chi on the matched successor pairs <s2', s1'> too.
    n_neighbors, bandwidth, ridge : hyper-parameters of the LWR that represents chi.

    Attributes (after ``fit``)
    --------------------------
    chi_ : LocallyWeightedRegression from embedded S2 to embedded S1.
    matched_fraction_ : share of target transitions within beta1.
    distances_ : (n2,) nearest-pattern distance of every target transition.
    match_index_ : (n2,) index of the nearest source transition.
    n_pairs_ : number of training pairs of chi.
    subspace_search_ : dict or None, the ``SubspaceSearch`` diagnostics when the common
        subspace was found automatically (``experiment.fit_chi``), else None.
    """

    subspace_search_ = None

    def __init__(
        self,
        source_space: StateSpace,
        target_space: StateSpace,
        beta1: float = MappingConfig.beta1,
        scale_subspace: bool = MappingConfig.scale_subspace,
        use_successors: bool = MappingConfig.use_successors,
        n_neighbors: int = MappingConfig.n_neighbors,
        bandwidth: float | None = None,
        ridge: float = 1e-6,
    ):
        for name, sp in (("source_space", source_space), ("target_space", target_space)):
            if not isinstance(sp, StateSpace):
                raise ValueError(f"{name}: expected a StateSpace, got {type(sp).__name__}")
            if not sp.subspace:
                raise ValueError(f"{name}: the common subspace is empty")
        if len(source_space.subspace) != len(target_space.subspace):
            raise ValueError(
                f"target_space: subspace {list(target_space.subspace)} has a different "
                f"dimension than the source subspace {list(source_space.subspace)}"
            )
        if len(source_space.subspace) > min(source_space.dim, target_space.dim):
            raise ValueError("source_space: d_c must not exceed min(d1, d2)")
        problem = pairing_problem(
            source_space, target_space, source_space.subspace, target_space.subspace
        )
        if problem:  # before fit: a KD-tree of patterns of two widths is a traceback
            raise ValueError(f"target_space: {problem}")
        self.source_space, self.target_space = source_space, target_space
        self.beta1 = positive("beta1", beta1)
        self.scale_subspace = bool(scale_subspace)
        self.use_successors = bool(use_successors)
        self.n_neighbors = positive_int("n_neighbors", n_neighbors)
        self.bandwidth, self.ridge = bandwidth, ridge
        LocallyWeightedRegression(n_neighbors, bandwidth, ridge)  # validates early
        self.chi_ = None

    def fit(
        self, S1: ArrayLike, S1_next: ArrayLike, S2: ArrayLike, S2_next: ArrayLike
    ) -> InterStateMapping:
        """Learn chi from n1 source and n2 target transitions; returns self.

        S1, S1_next : (n1, d1) source states and successors.
        S2, S2_next : (n2, d2) target states and successors.
        """
        d1, d2 = self.source_space.dim, self.target_space.dim
        S1, S1_next = as_batch("S1", S1, d1), as_batch("S1_next", S1_next, d1)
        S2, S2_next = as_batch("S2", S2, d2), as_batch("S2_next", S2_next, d2)
        if S1.shape != S1_next.shape:
            raise ValueError(
                f"S1_next: expected shape {S1.shape} to match S1, got {S1_next.shape}"
            )
        if S2.shape != S2_next.shape:
            raise ValueError(
                f"S2_next: expected shape {S2.shape} to match S2, got {S2_next.shape}"
            )
        P1 = project_patterns(self.source_space, S1, S1_next)
        P2 = project_patterns(self.target_space, S2, S2_next)
        if self.scale_subspace:
            scale = np.concatenate([P1, P2]).std(axis=0)
            scale[scale < 1e-12] = 1.0
            P1, P2 = P1 / scale, P2 / scale
        from scipy.spatial import cKDTree  # here: scipy.spatial is 0.2 s of a node's start

        dist, idx = cKDTree(P1).query(P2, k=1)
        ok = dist <= self.beta1
        self.distances_, self.match_index_ = dist, idx
        self.n_matched_ = int(ok.sum())
        self.matched_fraction_ = self.n_matched_ / S2.shape[0]
        if self.n_matched_ == 0:
            raise ValueError(
                f"beta1: no target transition lies within beta1={self.beta1:g} of a source "
                f"transition (closest {dist.min():.3g}); raise beta1 or collect more samples"
            )
        tgt, src = _all_combinations(P1, np.flatnonzero(ok), idx[ok])
        X = [self.target_space.embed(S2[tgt])]
        Y = [self.source_space.embed(S1[src])]
        if self.use_successors:
            X.append(self.target_space.embed(S2_next[tgt]))
            Y.append(self.source_space.embed(S1_next[src]))
        return self.set_training_set(np.concatenate(X), np.concatenate(Y))

    def training_set(self) -> tuple[np.ndarray, np.ndarray]:
        """The pairs chi was fitted on, in embedded coordinates: X (k, d2'), Y (k, d1')."""
        check_fitted(self, "chi_", "InterStateMapping")
        return self.chi_.X_, self.chi_.Y_

    def set_training_set(self, X: ArrayLike, Y: ArrayLike) -> InterStateMapping:
        """Rebuild chi from pairs published by another process (what ``training_set`` gave)."""
        X = as_batch(
            "X", X, self.target_space.embed(np.zeros((1, self.target_space.dim))).shape[1]
        )
        Y = as_batch(
            "Y", Y, self.source_space.embed(np.zeros((1, self.source_space.dim))).shape[1]
        )
        if X.shape[0] != Y.shape[0]:
            raise ValueError(f"Y: expected {X.shape[0]} rows to match X, got {Y.shape[0]}")
        self.n_pairs_ = X.shape[0]
        self.chi_ = LocallyWeightedRegression(self.n_neighbors, self.bandwidth, self.ridge).fit(
            X, Y
        )
        return self

    def predict(self, S2: ArrayLike) -> np.ndarray:
        """chi(s2) for target states (n, d2): source states (n, d1)."""
        check_fitted(self, "chi_", "InterStateMapping")
        S2 = as_batch("S2", S2, self.target_space.dim, allow_empty=True)
        if S2.shape[0] == 0:
            return np.empty((0, self.source_space.dim))
        return self.source_space.unembed(self.chi_.predict(self.target_space.embed(S2)))

    def diagnostics(self) -> dict[str, float]:
        """Matched fraction and distance statistics as a JSON-able dict."""
        check_fitted(self, "chi_", "InterStateMapping")
        d = self.distances_
        ok = d <= self.beta1
        return {
            "n_target": int(d.size),
            "n_matched": self.n_matched_,
            "matched_fraction": self.matched_fraction_,
            "n_pairs": self.n_pairs_,
            "beta1": self.beta1,
            "scale_subspace": self.scale_subspace,
            "distance_median": float(np.median(d)),
            "distance_p90": float(np.quantile(d, 0.9)),
            "distance_max": float(d.max()),
            "matched_distance_mean": float(d[ok].mean()),
            "source_subspace": list(self.source_space.subspace),
            "target_subspace": list(self.target_space.subspace),
            **({"subspace_search": self.subspace_search_} if self.subspace_search_ else {}),
        }


def _all_combinations(P1, tgt, src):
    """Expand matches (tgt[i], src[i]) to every source row whose pattern equals P1[src[i]].

    Target rows with equal patterns already match the same source row (same query), so
    only the source side needs expanding.  Returns index arrays (targets, sources).
    """
    _, group, counts = np.unique(P1, axis=0, return_inverse=True, return_counts=True)
    group = group.ravel()
    if counts.max() == 1:
        return tgt, src
    order = np.argsort(group, kind="stable")
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    g = group[src]
    reps = counts[g]
    tgt_out = np.repeat(tgt, reps)
    offsets = np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps)
    src_out = order[np.repeat(first[g], reps) + offsets]
    return tgt_out, src_out
