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
                     (see /work/scratch/cartpole_report.md for why the cart-pole needs it).
``squashed3``/``squashed4`` as ``angle3``/``angle4``, but every non-angle variable v enters
                     as tanh(v / scale_v).  The features are then bounded, so the greedy
                     look-ahead cannot chase the growth of a polynomial outside the sampled
                     region (unbounded features make the cart-pole FVI fixed point spin the
                     pole at ever higher |omega|), and the columns are O(1) (Gram matrix
                     condition ~1e3 instead of ~1e10).  ``for_system`` sets scale_v to the
                     half-width max(|low_v|, |high_v|) of the system's sampling box; built
                     directly, the scales default to 1 (pass ``scales`` to match).
"""
import numpy as np

FEATURE_SETS = ("quadratic", "quadratic_cross", "angle", "angle3", "angle4",
                "squashed3", "squashed4")
_POLY_DEGREE = {"angle3": 3, "angle4": 4, "squashed3": 3, "squashed4": 4}
_SQUASHED = ("squashed3", "squashed4")


class Features:
    """Phi: (..., d) states -> (..., p) features.

    Parameters
    ----------
    kind : {'quadratic', 'quadratic_cross', 'angle', 'angle3', 'angle4', 'squashed3', 'squashed4'}
    state_names : sequence of str, the state variables in order.
    angle_names : sequence of str, the variables that are angles (used by all but
        'quadratic' and 'quadratic_cross').
    scales : optional sequence of positive floats, one per state variable: the scale_v of
        the 'squashed*' sets (ignored by the others).  Default 1.
    """

    def __init__(self, kind, state_names, angle_names=(), scales=None):
        if kind not in FEATURE_SETS:
            raise ValueError(f"features: unknown feature set {kind!r}; expected one of {FEATURE_SETS}")
        self.kind = kind
        self.state_names = tuple(state_names)
        sc = np.ones(len(self.state_names)) if scales is None else np.asarray(scales, dtype=np.float64)
        if sc.shape != (len(self.state_names),) or not np.all(np.isfinite(sc)) or np.any(sc <= 0):
            raise ValueError(f"scales: expected {len(self.state_names)} positive finite values, got {scales!r}")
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

    @property
    def n_features(self):
        return len(self.names)

    @classmethod
    def for_system(cls, kind, system):
        scales = None
        if kind in _SQUASHED:
            scales = np.maximum(np.abs(system.state_low), np.abs(system.state_high))
        return cls(kind, system.state_names, system.angle_names, scales)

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

    def __call__(self, states):
        s = np.asarray(states, dtype=np.float64)
        if s.shape[-1] != len(self.state_names):
            raise ValueError(f"states: expected last dimension {len(self.state_names)}, got shape {s.shape}")
        lead = s.shape[:-1]
        s = s.reshape(-1, s.shape[-1])
        ones = np.ones((s.shape[0], 1))
        if self.kind == "quadratic":
            out = np.empty((s.shape[0], 2 * s.shape[1] + 1))
            out[:, 0:-1:2] = s ** 2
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
