"""Locally weighted regression (Section 3.3): local linear models around each query.

For a query q the k nearest training inputs (KD-tree) get Gaussian weights
w_i = exp(-|x_i - q|^2 / (2 h^2)) and a weighted least-squares affine model
y ~ b0 + B (x - q) is solved with a small ridge on B; the prediction is b0.
All queries of a batch are solved at once with batched ``numpy.linalg.solve``.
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
        D = self.tree_.data[idx] - Qs[:, None, :]  # (m, k, dx), centred at q
        Y = self.Y_[idx]  # (m, k, dy)
        DwT = (D * w[:, :, None]).transpose(0, 2, 1)  # (m, dx, k)
        dx = D.shape[2]
        # normal equations of the affine model [1, D] assembled block-wise, which
        # avoids building the (m, k, dx + 1) design matrix
        A = np.empty((Q.shape[0], dx + 1, dx + 1))
        A[:, 0, 0] = w.sum(axis=1)
        A[:, 1:, 0] = A[:, 0, 1:] = DwT.sum(axis=2)
        A[:, 1:, 1:] = DwT @ D
        A[:, np.arange(1, dx + 1), np.arange(1, dx + 1)] += (self.ridge * A[:, 0, 0])[:, None]
        b = np.empty((Q.shape[0], dx + 1, Y.shape[2]))
        b[:, 0] = np.einsum("mk,mko->mo", w, Y)
        b[:, 1:] = DwT @ Y
        try:
            coef = np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            coef = np.linalg.pinv(A) @ b
        return coef[:, 0, :]
