"""Locally weighted regression (Section 3.3): local linear models around each query.

For a query q the k nearest training inputs (KD-tree) get Gaussian weights
w_i = exp(-|x_i - q|^2 / (2 h^2)) and a weighted least-squares affine model
y ~ b0 + B (x - q) is solved with a small ridge on B; the prediction is b0.

The intercept is eliminated by centring at the weighted means (x_bar, y_bar): B solves
(sum_i w_i dx_i dx_i^T + ridge W I) B = sum_i w_i dx_i dy_i^T with dx_i = x_i - x_bar,
dy_i = y_i - y_bar, W = sum_i w_i, and b0 = y_bar + B^T (q - x_bar), the same model as
the (d + 1)-system with the intercept.  All queries of a batch are solved at once by a
Cholesky factorisation vectorised over the queries (a loop over the d x d entries, not
over queries): measured 40 % cheaper than batched ``numpy.linalg.solve`` of the
(d + 1)-systems, and closer to the exact solution (on the paper's experiments the two
differ by at most 1.3e-12, the old one's error; the centred one was within 2e-15).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

import numpy as np

from ._validation import as_batch, check_fitted, positive, positive_int

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

_CHUNK = 8192  # queries per batched solve: bounds the (chunk, k, d+1, d+1) temporaries


class LocallyWeightedRegression:
    """Memory-based local linear regression with vector-valued outputs.

    Parameters
    ----------
    n_neighbors : int, k nearest neighbours used per query (capped at the training size).
    bandwidth : float or None. Gaussian width h in (standardised) input units; ``None``
        uses, per query, the distance to its k-th neighbour (adaptive width).
    ridge : float, Tikhonov term on the slope, relative to the summed weights.
    standardize : bool, scale inputs by the training standard deviation before
        measuring distances (inputs in mixed units such as m and m/s).
    n_jobs : int, threads of ``predict`` (-1: one per core); results do not depend on it.
    """

    def __init__(
        self,
        n_neighbors: int = 16,
        bandwidth: float | None = None,
        ridge: float = 1e-6,
        standardize: bool = True,
        n_jobs: int = 1,
    ):
        self.n_neighbors = positive_int("n_neighbors", n_neighbors)
        self.bandwidth = None if bandwidth is None else positive("bandwidth", bandwidth)
        self.ridge = positive("ridge", ridge, allow_zero=True)
        self.standardize = bool(standardize)
        if n_jobs != -1:
            positive_int("n_jobs", n_jobs)
        self.n_jobs = int(n_jobs)
        self.tree_ = None

    def fit(self, X: ArrayLike, Y: ArrayLike) -> LocallyWeightedRegression:
        """Store the training set. X: (n, dx) inputs, Y: (n, dy) or (n,) outputs."""
        X = as_batch("X", X)
        Y = np.asarray(Y, dtype=np.float64)
        self._squeeze = Y.ndim == 1
        Y = as_batch("Y", Y[:, None] if self._squeeze else Y)
        if Y.shape[0] != X.shape[0]:
            raise ValueError(f"Y: expected {X.shape[0]} rows to match X, got {Y.shape[0]}")
        scale = X.std(axis=0) if self.standardize else np.ones(X.shape[1])
        scale[scale < 1e-12] = 1.0
        self.X_, self.Y_, self.scale_ = X, Y, scale
        from scipy.spatial import cKDTree  # here: scipy.spatial is 0.2 s of a node's start

        self.tree_ = cKDTree(X / scale)
        # the standardised inputs beside the outputs: one gather per query fetches both
        self.XY_ = np.hstack([self.tree_.data, Y])
        return self

    @property
    def n_inputs(self) -> int:
        check_fitted(self, "tree_", "LocallyWeightedRegression")
        return self.X_.shape[1]

    def predict(self, Xq: ArrayLike) -> np.ndarray:
        """Predictions at Xq (m, dx): (m, dy), or (m,) when fitted on a 1-D Y."""
        check_fitted(self, "tree_", "LocallyWeightedRegression")
        Xq = as_batch("Xq", Xq, self.X_.shape[1], allow_empty=True)
        out = np.empty((Xq.shape[0], self.Y_.shape[1]))
        threads = (os.cpu_count() or 1) if self.n_jobs == -1 else self.n_jobs
        chunk = _CHUNK if threads == 1 else max(256, min(_CHUNK, -(-Xq.shape[0] // threads)))
        starts = range(0, Xq.shape[0], chunk)

        def work(start):
            out[start : start + chunk] = self._predict_chunk(Xq[start : start + chunk])

        if threads > 1 and len(starts) > 1:
            # numpy and the KD-tree release the GIL: chunks run in parallel, and every row's
            # result is the same as in one thread
            with ThreadPoolExecutor(threads) as pool:
                list(pool.map(work, starts))
        else:
            for start in starts:
                work(start)
        return out[:, 0] if self._squeeze else out

    def _predict_chunk(self, Q):
        k = min(self.n_neighbors, self.X_.shape[0])
        Qs = Q / self.scale_
        dist, idx = self.tree_.query(Qs, k=k)
        if k == 1:
            return self.Y_[idx]
        h = self.bandwidth if self.bandwidth is not None else np.maximum(dist[:, -1:], 1e-12)
        w = np.exp(-0.5 * (dist / h) ** 2)  # (m, k)
        w = np.maximum(w, 1e-300)  # far neighbours still count a little: avoids 0/0
        dx = Qs.shape[1]
        G = self.XY_[idx]  # (m, k, dx + dy): inputs and outputs in one gather
        W = w.sum(axis=1)
        mean = np.einsum("mk,mkj->mj", w, G) / W[:, None]  # (m, dx + dy)
        G -= mean[:, None, :]
        Gw = G * w[:, :, None]
        M = Gw[:, :, :dx].transpose(0, 2, 1) @ G  # (m, dx, dx + dy): both moment blocks
        C = M[:, :, :dx]
        C[:, np.arange(dx), np.arange(dx)] += (self.ridge * W)[:, None]
        B, ok = _cholesky_solve(C, M[:, :, dx:])
        if not ok.all():
            # singular without ridge (e.g. neighbours on a line): minimum-norm slope
            bad = ~ok
            B[bad] = np.linalg.pinv(C[bad]) @ M[bad, :, dx:]
        return mean[:, dx:] + np.einsum("mi,miy->my", Qs - mean[:, :dx], B)


def _cholesky_solve(C: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve C B = c for symmetric positive definite C (m, p, p) and c (m, p, q).

    Vectorised over the m systems (each entry of the factor is an (m,) array), so the
    cost is O(p^3) numpy operations on long arrays instead of m small LAPACK calls.
    Returns B (m, p, q) and ok (m,): False where a pivot was not positive beyond
    rounding (the system is singular; B is then not a solution and the caller falls
    back).
    """
    p = C.shape[1]
    Ct = np.ascontiguousarray(C.transpose(1, 2, 0))  # (p, p, m)
    ct = np.ascontiguousarray(c.transpose(1, 2, 0))  # (p, q, m)
    L = [[None] * p for _ in range(p)]
    inv = [None] * p
    ok = np.ones(C.shape[0], dtype=bool)
    for j in range(p):
        s = Ct[j, j].copy()
        for r in range(j):
            s -= L[j][r] * L[j][r]
        # a pivot lost to rounding (<= 1e-10 of its diagonal) marks a singular system
        good = s > 1e-10 * Ct[j, j]
        ok &= good
        inv[j] = 1.0 / np.sqrt(np.where(good, s, 1.0))
        for i in range(j + 1, p):
            v = Ct[i, j].copy()
            for r in range(j):
                v -= L[i][r] * L[j][r]
            L[i][j] = v * inv[j]
    z = [None] * p  # L z = c
    for i in range(p):
        v = ct[i].copy()
        for r in range(i):
            v -= L[i][r] * z[r]
        z[i] = v * inv[i]
    B = [None] * p  # L^T B = z
    for i in reversed(range(p)):
        v = z[i]  # z[i] is not needed after this: solved in place
        for r in range(i + 1, p):
            v -= L[r][i] * B[r]
        B[i] = v * inv[i]
    return np.stack(B).transpose(2, 0, 1), ok
