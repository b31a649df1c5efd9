"""Automatic discovery of the common subspace S_c that Algorithm 2 is handed.

The paper names S_c by hand (single mass (x1, v1) <-> double mass (x1, v1); pendulum
(theta, omega) <-> cart-pole (theta, omega)).  ``SubspaceSearch`` finds it from the same
transitions Algorithm 2 learns chi from, plus the two task descriptions.

Candidates
----------
Every set of k pairs (source variable, target variable), k = 1 .. min(d1, d2), each
variable used at most once.  The descriptions prune them: an angle pairs only with an
angle, and units must agree where both tasks give them.  A candidate is a *set* of pairs
(source combinations in the source's order times target permutations), so the same pairs
listed in another order are one candidate.

Score (nats)
------------
For a candidate the patterns <s_c, s_c'> of each task are built as in Algorithm 2,
unit-free: every linear variable pair is divided by its standard deviation pooled over
both tasks, states and successors (one scale per pair keeps the s -> s' relation and
the offset between the tasks); an angle enters as (cos, sin) divided by its pooled
circular spread sqrt(var cos + var sin).  The control is the same patterns with the
successors shuffled (a row permutation of s_c' alone): it keeps every marginal and
destroys the dynamics.  With log r the log distance of a pattern to its ``n_neighbors``-th
nearest pattern of the other task (cKDTree) and D = 2 k the intrinsic dimension of a
pattern (an angle is one dimension although it takes two columns),

    forward  = D * (mean log r(shuffled target -> shuffled source) - mean log r(target -> source))
    backward = the same with the roles of the tasks swapped
    score    = (forward + backward) / 2.

This is the Kozachenko-Leonenko / Wang-Kulkarni-Verdu k-NN estimate of a difference of
cross-entropies (both terms have the same sample sizes, so the constants cancel):
forward ~ I_target(s_c; s_c') - [KL(q || p) - KL(q_shuffled || p_shuffled)], the
information the target's subspace carries about its successor minus the divergence the
*dynamics* add to the divergence of the marginals (p, q: source, target pattern
densities).  It is positive when the two tasks move alike in S_c, near 0 for variables
without dynamics, and negative when the dynamics disagree (the control fails).  Being in
nats, it is comparable across k: the raw log-distance ratio is not, since nearest
neighbour distances in 2k dimensions shrink like n^(-1/2k) (curse of dimensionality);
the factor D undoes that.

Why this rule (tuned on held-out seeds 100-119, n = 1000; seeds 0-9 were only reported):

* the factor D: on the single mass paired with itself, (x1, v1) <-> (x1, v1) and
  x1 <-> x1 tie without it at n = 250 (0.478 vs 0.475 nats per dimension); with it they
  score 1.91 vs 0.95, and the deterministic 2-variable pattern grows by log 4 per 4x
  samples (1.91, 3.24, 4.65 at n = 250, 1000, 4000) while the 1-variable one stays at 0.95;
* both directions: forward alone picked (x1, v1) on the mass pair in 19/20 seeds (worst
  margin -0.001 nats over (x1, v1) <-> (x2, v2)), the average in 20/20 (worst +0.075);
* shuffling both sides: a query-side-only control (target shuffled, source kept) also won
  20/20 but rewards any persistence s' ~ s: with a target distractor oscillating at another
  frequency it scored the wrong 2-variable pairing 3.3 against 3.6 for a right
  1-variable one, where this score gives 0.3 against 1.2 (reversed or no dynamics: < 0);
* n_neighbors: 1, 3, 5, 8 all 20/20 on both experiments; the mass margin's mean/sd grows
  2.7 -> 3.3 -> 3.6 from k = 1 to 5 to 8 while the estimate shrinks (pendulum margin
  2.46 -> 2.09 -> 1.87 nats); 5 is the compromise.  n_shuffles 1, 2, 4: no clear effect.

The permutations are drawn once per fit from ``seed`` and shared by all candidates
(common random numbers), so the result does not depend on the order of the state
variables and differences between candidates carry less noise.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from ._validation import as_batch, check_fitted, positive_int

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

_TINY = 1e-10  # floor of a pattern distance (standardised units): duplicate rows


class TaskVariables:
    """What the search needs of a task: state names, units ("" = not given), angles."""

    def __init__(self, name: str, task: object):
        if isinstance(task, Mapping):  # a task description (core.task_description)
            if "state_names" not in task:
                raise ValueError(f"{name}: task description needs 'state_names'")
            names = task["state_names"]
            units = task.get("state_units") or [""] * len(names)
            angles = task.get("angle_names") or ()
        elif hasattr(task, "state_names"):
            names = task.state_names
            units = getattr(task, "state_units", None) or [""] * len(names)
            angles = getattr(task, "angle_names", ()) or ()
        else:
            raise ValueError(
                f"{name}: expected a System or a task-description dict with 'state_names', "
                f"got {type(task).__name__}"
            )
        self.names = tuple(str(n) for n in names)
        self.units = tuple("" if u is None else str(u) for u in units)
        self.angles = tuple(str(a) for a in angles)
        if not self.names:
            raise ValueError(f"{name}: state_names is empty")
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"{name}: duplicate state_names {list(self.names)}")
        if len(self.units) != len(self.names):
            raise ValueError(
                f"{name}: state_units has {len(self.units)} entries for "
                f"{len(self.names)} state_names"
            )
        bad = [a for a in self.angles if a not in self.names]
        if bad:
            raise ValueError(f"{name}: angle_names {bad} are not in state_names")

    @property
    def dim(self) -> int:
        return len(self.names)

    def is_angle(self, i: int) -> bool:
        return self.names[i] in self.angles


def candidate_pairings(
    source: TaskVariables, target: TaskVariables, max_dim: int | None = None
) -> list[tuple[tuple[int, ...], tuple[int, ...]]]:
    """Admissible pairings (source indices, target indices), each set of pairs once.

    Angles pair only with angles; units must agree where both are given.
    """
    ok = np.array(
        [
            [
                source.is_angle(i) == target.is_angle(j)
                and (
                    not source.units[i]
                    or not target.units[j]
                    or source.units[i] == target.units[j]
                )
                for j in range(target.dim)
            ]
            for i in range(source.dim)
        ],
        dtype=bool,
    )
    top = min(source.dim, target.dim) if max_dim is None else min(max_dim, source.dim, target.dim)
    out = []
    for k in range(1, top + 1):
        for A in itertools.combinations(range(source.dim), k):
            allowed = [np.flatnonzero(ok[i]) for i in A]
            for B in itertools.product(*allowed):
                if len(set(B)) == k:
                    out.append((A, tuple(int(j) for j in B)))
    return out


def pairing_problem(
    source: object, target: object, source_names: Sequence[str], target_names: Sequence[str]
) -> str | None:
    """Why Algorithm 2 cannot embed the given common subspace, or None.

    ``source``, ``target``: what ``TaskVariables`` takes (a System, its class, a task
    description, a ``StateSpace``); ``source_names[i]`` is paired with ``target_names[i]``.
    An angle enters a pattern as (cos, sin), so it pairs only with an angle: a pair of an
    angle and a linear variable gives patterns of different widths (the KD-tree's
    ``x must consist of vectors of length ...``) or, where two such pairs cancel out,
    columns that mean different things.  The answer names both variables and a pairing
    that would work (the same rule as ``candidate_pairings``: angles with angles, units
    agreeing where both tasks give them).
    """
    src, tgt = TaskVariables("source", source), TaskVariables("target", target)
    if len(source_names) != len(target_names):
        return (
            f"Algorithm 2 pairs the subspace variables in order, but the source has "
            f"{len(source_names)} ({list(source_names)}) and the target {len(target_names)} "
            f"({list(target_names)})"
        )
    for a, b in zip(source_names, target_names):
        i, j = src.names.index(a), tgt.names.index(b)
        if src.is_angle(i) != tgt.is_angle(j):

            def what(task, k):
                unit = f", {task.units[k]}" if task.units[k] else ""
                return f"({'an angle' if task.is_angle(k) else 'not an angle'}{unit})"

            hint = _admissible_hint(src, tgt, source_names)
            return (
                f"Algorithm 2 cannot pair the source's {a!r} {what(src, i)} with the "
                f"target's {b!r} {what(tgt, j)}: an angle enters a pattern as (cos, sin) "
                f"and pairs only with an angle; {hint}"
            )
    return None


def _admissible_hint(src: TaskVariables, tgt: TaskVariables, source_names) -> str:
    # a target list for the source's names, each pair as candidate_pairings admits it:
    # the same name first, then the same unit, then the first one left
    chosen = []
    for a in source_names:
        i = src.names.index(a)
        fits = [
            j
            for j in range(tgt.dim)
            if j not in chosen
            and src.is_angle(i) == tgt.is_angle(j)
            and (not src.units[i] or not tgt.units[j] or src.units[i] == tgt.units[j])
        ]
        if not fits:
            return (
                f"no target variable is left to pair with {a!r} (angles pair with angles, "
                f"and units agree where both tasks give them); choose other source "
                f"variables, or mapping.subspace: auto to find a pairing from the transitions"
            )
        fits.sort(key=lambda j: (tgt.names[j] != a, tgt.units[j] != src.units[i]))
        chosen.append(fits[0])
    names = ", ".join(tgt.names[j] for j in chosen)
    return (
        f"e.g. target.subspace: [{names}] for source.subspace: [{', '.join(source_names)}], "
        f"or mapping.subspace: auto to find a pairing from the transitions"
    )


def _pair_columns(
    source: TaskVariables, target: TaskVariables, A, B, S1, S1n, S2, S2n
) -> tuple[np.ndarray, ...]:
    """Unit-free pattern halves of one candidate: (s_c1, s_c1', s_c2, s_c2')."""
    parts = [[], [], [], []]
    for i, j in zip(A, B):
        cols = (S1[:, i], S1n[:, i], S2[:, j], S2n[:, j])
        if source.is_angle(i):
            cos = [np.cos(c) for c in cols]
            sin = [np.sin(c) for c in cols]
            scale = np.sqrt(np.concatenate(cos).var() + np.concatenate(sin).var())
            scale = scale if scale > 1e-12 else 1.0
            for p, c, s in zip(parts, cos, sin):
                p += [c / scale, s / scale]
        else:
            scale = np.concatenate(cols).std()
            scale = scale if scale > 1e-12 else 1.0
            for p, c in zip(parts, cols):
                p.append(c / scale)
    return tuple(np.stack(p, axis=1) for p in parts)


def _mean_log_nn(ref: np.ndarray, query: np.ndarray, k: int) -> float:
    """Mean log distance of each query row to its k-th nearest ref row."""
    from scipy.spatial import cKDTree  # here: scipy.spatial is 0.2 s of a node's start

    d, _ = cKDTree(ref).query(query, k=[k])
    return float(np.log(np.maximum(d[:, 0], _TINY)).mean())


class SubspaceSearch:
    """Find the common subspace S_c from transitions of both tasks (an estimator).

    Parameters
    ----------
    n_neighbors : int >= 1, the k of the k-th nearest pattern distance.
    n_shuffles : int >= 1, successor shuffles averaged in the control.
    max_dim : int or None, largest k tried (None: min(d1, d2)).
    seed : int, seed of the shuffles; the result is a function of it and the data.

    Attributes (after ``fit``)
    --------------------------
    subspace_ : (source names, target names), best candidate, pairs in source order.
    ranking_ : list of dicts, best first: source, target, k, score and the raw quantities.
    n_candidates_ : int, candidates scored.
    seconds_ : float, wall time of ``fit``.
    """

    def __init__(
        self,
        n_neighbors: int = 5,
        n_shuffles: int = 2,
        max_dim: int | None = None,
        seed: int = 0,
    ):
        self.n_neighbors = positive_int("n_neighbors", n_neighbors)
        self.n_shuffles = positive_int("n_shuffles", n_shuffles)
        self.max_dim = None if max_dim is None else positive_int("max_dim", max_dim)
        self.seed = positive_int("seed", seed, minimum=0)
        self.ranking_ = None

    def fit(
        self,
        source: object,
        target: object,
        S1: ArrayLike,
        S1_next: ArrayLike,
        S2: ArrayLike,
        S2_next: ArrayLike,
    ) -> SubspaceSearch:
        """Score every admissible pairing; returns self.

        source, target : System objects or task-description dicts (``System.describe()``).
        S1, S1_next : (n1, d1) source states and successors.
        S2, S2_next : (n2, d2) target states and successors.
        """
        t0 = time.perf_counter()
        src, tgt = TaskVariables("source", source), TaskVariables("target", target)
        S1, S1n = as_batch("S1", S1, src.dim), as_batch("S1_next", S1_next, src.dim)
        S2, S2n = as_batch("S2", S2, tgt.dim), as_batch("S2_next", S2_next, tgt.dim)
        for name, a, b in (("S1_next", S1, S1n), ("S2_next", S2, S2n)):
            if a.shape != b.shape:
                raise ValueError(
                    f"{name}: expected shape {a.shape} to match {name[:2]}, got {b.shape}"
                )
        for name, a in (("S1", S1), ("S2", S2)):
            if a.shape[0] <= self.n_neighbors:
                raise ValueError(
                    f"{name}: {a.shape[0]} transitions; at least n_neighbors + 1 = "
                    f"{self.n_neighbors + 1} are needed"
                )
        cands = candidate_pairings(src, tgt, self.max_dim)
        if not cands:
            raise ValueError(
                "target: no source/target variable pair is admissible (angles pair only with "
                "angles, units must agree); check state_units and angle_names"
            )
        rng = np.random.default_rng(self.seed)
        perms1 = [rng.permutation(S1.shape[0]) for _ in range(self.n_shuffles)]
        perms2 = [rng.permutation(S2.shape[0]) for _ in range(self.n_shuffles)]
        rows = [self._score(src, tgt, A, B, S1, S1n, S2, S2n, perms1, perms2) for A, B in cands]
        rows.sort(key=lambda r: (-r["score"], r["k"], r["key"]))
        for r in rows:
            del r["key"]
        self.ranking_ = rows
        self.subspace_ = (tuple(rows[0]["source"]), tuple(rows[0]["target"]))
        self.n_candidates_ = len(rows)
        self.n_source_, self.n_target_ = S1.shape[0], S2.shape[0]
        self.seconds_ = time.perf_counter() - t0
        return self

    def _score(self, src, tgt, A, B, S1, S1n, S2, S2n, perms1, perms2) -> dict[str, Any]:
        a, an, b, bn = _pair_columns(src, tgt, A, B, S1, S1n, S2, S2n)
        P1, P2 = np.hstack([a, an]), np.hstack([b, bn])
        k = self.n_neighbors
        real_f, real_b = _mean_log_nn(P1, P2, k), _mean_log_nn(P2, P1, k)
        ctrl_f, ctrl_b = [], []
        for p1, p2 in zip(perms1, perms2):
            Q1, Q2 = np.hstack([a, an[p1]]), np.hstack([b, bn[p2]])
            ctrl_f.append(_mean_log_nn(Q1, Q2, k))
            ctrl_b.append(_mean_log_nn(Q2, Q1, k))
        dim = 2 * len(A)
        forward = dim * (float(np.mean(ctrl_f)) - real_f)
        backward = dim * (float(np.mean(ctrl_b)) - real_b)
        pairs = sorted((src.names[i], tgt.names[j]) for i, j in zip(A, B))
        return {
            "source": [src.names[i] for i in A],
            "target": [tgt.names[j] for j in B],
            "k": len(A),
            "score": 0.5 * (forward + backward),
            "forward": forward,
            "backward": backward,
            "log_nn_target_to_source": real_f,
            "log_nn_source_to_target": real_b,
            "log_nn_shuffled_target_to_source": float(np.mean(ctrl_f)),
            "log_nn_shuffled_source_to_target": float(np.mean(ctrl_b)),
            "key": pairs,
        }

    def diagnostics(self) -> dict[str, Any]:
        """Chosen subspace, the ranking with scores and raw quantities, timing: JSON-able."""
        check_fitted(self, "ranking_", "SubspaceSearch")
        return {
            "subspace": {"source": list(self.subspace_[0]), "target": list(self.subspace_[1])},
            "score": self.ranking_[0]["score"],
            "margin": (
                self.ranking_[0]["score"] - self.ranking_[1]["score"]
                if len(self.ranking_) > 1
                else None
            ),
            "ranking": [dict(r) for r in self.ranking_],
            "n_candidates": self.n_candidates_,
            "n_source": self.n_source_,
            "n_target": self.n_target_,
            "n_neighbors": self.n_neighbors,
            "n_shuffles": self.n_shuffles,
            "seed": self.seed,
            "seconds": self.seconds_,
        }
