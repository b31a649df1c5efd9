"""Feature maps Phi(s) for the linear value function V(s) = Psi^T Phi(s) (Equation 1).

``quadratic`` is the paper's choice (Section 6.1.2): for every state variable s_i the
pair (s_i^2, s_i), then a constant 1.  Richer maps are available behind the same name
parameter:

``quadratic_cross``  every monomial of degree <= 2, cross terms included.
``angle``            as ``quadratic_cross``, but on a base vector in which each angle is
                     replaced by (cos theta, sin theta): it can represent pendulum energy.
``angle3``/``angle4`` every monomial of degree <= 3 / <= 4 of the same base vector, with
                     at most one factor sin(theta) per angle (sin^2 = 1 - cos^2 would only
                     repeat a column).  Degree 4 contains the square of the pole energy,
                     (E - E_top)^2, whose shape gives an energy-pumping greedy policy
                     (the cart-pole swing-up needs it; docs/features.md compares the sets).
``squashed3``/``squashed4`` as ``angle3``/``angle4``, but every non-angle variable v enters
                     as tanh(v / scale_v).  The features are then bounded, so the greedy
                     look-ahead cannot chase the growth of a polynomial outside the sampled
                     region (unbounded features make the cart-pole FVI fixed point spin the
                     pole at ever higher |omega|), and the columns are O(1) (Gram matrix
                     condition ~1e3 instead of ~1e10).  ``for_system`` sets scale_v to the
                     half-width max(|low_v|, |high_v|) of the system's sampling box; built
                     directly, the scales default to 1 (pass ``scales`` to match).
``hat<k>``           tensor-product hat functions (the basis of multilinear interpolation)
                     on a grid of k nodes per variable spanning the box [low, high]; an
                     angle gets k nodes around the circle (periodic).  Outside the box a
                     non-angle variable is clamped to it, so every feature lies in [0, 1],
                     at most 2^d are non-zero and they sum to 1 (partition of unity).
``rbf<k>``           tensor-product Gaussian radial bases on the same grid of centres, width
                     sigma = half the node spacing (angles: the chord distance between
                     (cos, sin) points), normalised per variable to sum to 1: bounded in
                     [0, 1], a partition of unity, constant extrapolation outside the box.
                     ``hat``/``rbf`` take either one k for every variable (``hat5``) or one
                     per variable (``hat9x9x5x5``).  ``for_system`` sets the box to the
                     system's sampling box; built directly it is [-1, 1] unless ``low`` and
                     ``high`` are passed.  p = prod(k) features (no constant column: the
                     partition of unity already spans it).
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Sequence

    from numpy.typing import ArrayLike

    from .systems import System

FEATURE_SETS = (
    "quadratic",
    "quadratic_cross",
    "angle",
    "angle3",
    "angle4",
    "squashed3",
    "squashed4",
)
_POLY_DEGREE = {"angle3": 3, "angle4": 4, "squashed3": 3, "squashed4": 4}
_SQUASHED = ("squashed3", "squashed4")
# grid families: name pattern, e.g. hat5 or rbf9x9x5x5 (one k per variable)
GRID_FAMILIES = ("hat", "rbf")
_GRID_RE = re.compile(r"^(hat|rbf)(\d+(?:x\d+)*)$")
_RBF_WIDTH = 0.5  # sigma / node spacing


class FeatureMap(Protocol):
    """A feature map Phi: states (..., d) -> features (..., p); ``Features`` is one."""

    n_features: int

    def __call__(self, states: ArrayLike) -> np.ndarray: ...


def _parse_grid(kind):
    """('hat'|'rbf', (k, ...)) for a grid feature-set name, or None for any other name."""
    m = _GRID_RE.match(kind) if isinstance(kind, str) else None
    if m is None:
        return None
    return m.group(1), tuple(int(k) for k in m.group(2).split("x"))


def is_feature_set(kind: str) -> bool:
    """True if ``kind`` names a feature set (a fixed name or a valid grid name)."""
    if kind in FEATURE_SETS:
        return True
    g = _parse_grid(kind)
    return g is not None and all(k >= 2 for k in g[1])


class Features:
    """Phi: (..., d) states -> (..., p) features.

    Parameters
    ----------
    kind : {'quadratic', 'quadratic_cross', 'angle', 'angle3', 'angle4', 'squashed3',
        'squashed4'} or a grid name 'hat<k>' / 'rbf<k>' (k >= 2 nodes per variable, or
        one k per variable joined by 'x', e.g. 'hat9x9x5x5').
    state_names : sequence of str, the state variables in order.
    angle_names : sequence of str, the variables that are angles (used by all but
        'quadratic' and 'quadratic_cross').
    scales : optional sequence of positive floats, one per state variable: the scale_v of
        the 'squashed*' sets (ignored by the others).  Default 1.
    low, high : optional sequences of floats, one per state variable: the box spanned by
        the grid of 'hat*'/'rbf*' (ignored for angles, which span the circle, and by the
        other sets).  Default [-1, 1].
    """

    def __init__(
        self,
        kind: str,
        state_names: Sequence[str],
        angle_names: Sequence[str] = (),
        scales: ArrayLike | None = None,
        low: ArrayLike | None = None,
        high: ArrayLike | None = None,
    ):
        grid = _parse_grid(kind)
        if kind not in FEATURE_SETS and grid is None:
            raise ValueError(
                f"features: unknown feature set {kind!r}; expected one of "
                f"{FEATURE_SETS} or 'hat<k>'/'rbf<k>' (e.g. 'hat5', 'rbf9x9x5x5')"
            )
        self.kind = kind
        if grid is not None:
            self._init_grid(grid, state_names, angle_names, low, high)
            return
        self.state_names = tuple(state_names)
        sc = (
            np.ones(len(self.state_names))
            if scales is None
            else np.asarray(scales, dtype=np.float64)
        )
        if sc.shape != (len(self.state_names),) or not np.all(np.isfinite(sc)) or np.any(sc <= 0):
            raise ValueError(
                f"scales: expected {len(self.state_names)} positive finite values, got {scales!r}"
            )
        self.scales = sc
        self.angle_idx = [self.state_names.index(a) for a in angle_names if a in self.state_names]
        if kind == "quadratic":
            names = []
            for n in self.state_names:
                names += [f"{n}^2", n]
            self.names = names + ["1"]
            return
        base, is_sin = [], []
        for i, n in enumerate(self.state_names):
            if kind != "quadratic_cross" and i in self.angle_idx:
                base += [f"cos({n})", f"sin({n})"]
                is_sin += [False, True]
            else:
                base.append(f"tanh({n}/{sc[i]:g})" if kind in _SQUASHED else n)
                is_sin.append(False)
        if kind in _POLY_DEGREE:
            monomials = _monomials(len(base), _POLY_DEGREE[kind], np.array(is_sin))
            self.names = [("*".join(base[i] for i in m) if m else "1") for m in monomials]
            self._layers = _layers(monomials)
            return
        iu, ju = np.triu_indices(len(base))
        self._pairs = (iu, ju)
        self.names = [f"{base[i]}*{base[j]}" for i, j in zip(iu, ju)] + base + ["1"]

    def _init_grid(self, grid, state_names, angle_names, low, high):
        family, ks = grid
        self.family = family
        self.state_names = tuple(state_names)
        d = len(self.state_names)
        if len(ks) == 1:
            ks = ks * d
        if len(ks) != d or any(k < 2 for k in ks):
            raise ValueError(
                f"features: {self.kind!r} needs one node count >= 2 for all "
                f"{d} variables or one per variable"
            )
        self.resolution = ks
        self.scales = np.ones(d)
        self.angle_idx = [self.state_names.index(a) for a in angle_names if a in self.state_names]
        lo = -np.ones(d) if low is None else np.asarray(low, dtype=np.float64)
        hi = np.ones(d) if high is None else np.asarray(high, dtype=np.float64)
        for name, v in (("low", lo), ("high", hi)):
            if v.shape != (d,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name}: expected {d} finite values, got {v.tolist()}")
        if np.any(hi <= lo):
            raise ValueError(
                f"high: every entry must exceed low, got low={lo.tolist()}, high={hi.tolist()}"
            )
        self.low, self.high = lo, hi
        self.centers = []
        for i, k in enumerate(ks):
            if i in self.angle_idx:
                self.centers.append(-np.pi + 2 * np.pi * np.arange(k) / k)
            else:
                self.centers.append(np.linspace(lo[i], hi[i], k))
        self.names = [
            "*".join(
                f"{family}({n}@{self.centers[i][j]:.3g})"
                for i, (n, j) in enumerate(zip(self.state_names, idx))
            )
            for idx in np.ndindex(*ks)
        ]

    def _grid_1d(self, i, v):
        """(n, k_i) per-variable factors of a grid set for the values v (n,) of variable i."""
        c = self.centers[i]
        k = c.size
        if i in self.angle_idx:
            h = 2 * np.pi / k
            if self.family == "hat":
                # periodic: position in node units on the circle
                u = ((v - c[0]) % (2 * np.pi)) / h
                j = np.minimum(np.floor(u).astype(int), k - 1)
                t = u - j
                out = np.zeros((v.size, k))
                r = np.arange(v.size)
                out[r, j] = 1.0 - t
                out[r, (j + 1) % k] += t
                return out
            sig = _RBF_WIDTH * 2 * np.sin(h / 2)  # chord length of one spacing
            d2 = 2.0 - 2.0 * np.cos(v[:, None] - c[None, :])
        else:
            h = (self.high[i] - self.low[i]) / (k - 1)
            w = np.clip(v, self.low[i], self.high[i])
            if self.family == "hat":
                return np.maximum(0.0, 1.0 - np.abs(w[:, None] - c[None, :]) / h)
            sig = _RBF_WIDTH * h
            d2 = (w[:, None] - c[None, :]) ** 2
        g = np.exp(-(d2 - d2.min(axis=1, keepdims=True)) / (2 * sig * sig))
        return g / g.sum(axis=1, keepdims=True)

    def _grid_features(self, s):
        out = np.ones((s.shape[0], 1))
        for i in range(s.shape[1]):
            f = self._grid_1d(i, s[:, i])
            out = (out[:, :, None] * f[:, None, :]).reshape(s.shape[0], -1)
        return out

    @property
    def n_features(self) -> int:
        return len(self.names)

    @classmethod
    def for_system(cls, kind: str, system: System) -> Features:
        scales = low = high = None
        if kind in _SQUASHED:
            scales = np.maximum(np.abs(system.state_low), np.abs(system.state_high))
        if _parse_grid(kind) is not None:
            low, high = system.state_low, system.state_high
        return cls(kind, system.state_names, system.angle_names, scales, low, high)

    def _base(self, s):
        squash = self.kind in _SQUASHED
        if not squash and (self.kind == "quadratic_cross" or not self.angle_idx):
            return s
        cols = []
        for i in range(s.shape[1]):
            if i in self.angle_idx:
                cols += [np.cos(s[:, i]), np.sin(s[:, i])]
            else:
                cols.append(np.tanh(s[:, i] / self.scales[i]) if squash else s[:, i])
        return np.stack(cols, axis=1)

    def __call__(self, states: ArrayLike) -> np.ndarray:
        s = np.asarray(states, dtype=np.float64)
        if s.shape[-1] != len(self.state_names):
            raise ValueError(
                f"states: expected last dimension {len(self.state_names)}, got shape {s.shape}"
            )
        lead = s.shape[:-1]
        s = s.reshape(-1, s.shape[-1])
        if hasattr(self, "family"):
            out = self._grid_features(s)
            return out.reshape(*lead, out.shape[-1])
        ones = np.ones((s.shape[0], 1))
        if self.kind == "quadratic":
            out = np.empty((s.shape[0], 2 * s.shape[1] + 1))
            out[:, 0:-1:2] = s**2
            out[:, 1:-1:2] = s
            out[:, -1] = 1.0
        elif self.kind in _POLY_DEGREE:
            z = self._base(s)
            out = np.empty((s.shape[0], self.n_features))
            out[:, 0] = 1.0
            for (c0, c1), parents, factors in self._layers:
                np.multiply(out[:, parents], z[:, factors], out=out[:, c0:c1])
        else:
            z = self._base(s)
            iu, ju = self._pairs
            out = np.concatenate([z[:, iu] * z[:, ju], z, ones], axis=1)
        return out.reshape(*lead, out.shape[-1])


def _monomials(n_base, degree, is_sin):
    """Index tuples (non-decreasing) of all monomials of degree <= ``degree``, constant
    first, keeping at most one factor of every sin column."""
    out, layer = [()], [()]
    for _ in range(degree):
        nxt = []
        for m in layer:
            for j in range(m[-1] if m else 0, n_base):
                if is_sin[j] and j in m:
                    continue
                nxt.append(m + (j,))
        out += nxt
        layer = nxt
    return out


def _layers(monomials):
    """Per degree: ((first, end) column range, parent columns, base factors) so that each
    degree's monomials are their degree-1-lower parent times one base column: one product
    per degree."""
    index = {m: i for i, m in enumerate(monomials)}
    layers = {}
    for m in monomials[1:]:
        layers.setdefault(len(m), []).append((index[m], index[m[:-1]], m[-1]))
    out = []
    for d in sorted(layers):
        cols, parents, factors = (np.array(v) for v in zip(*layers[d]))
        # monomials are listed degree by degree, so a layer's columns are one range
        assert np.array_equal(cols, np.arange(cols[0], cols[-1] + 1))
        out.append(((int(cols[0]), int(cols[-1]) + 1), parents, factors))
    return out
