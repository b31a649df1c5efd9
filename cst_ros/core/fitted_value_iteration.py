"""Fitted value iteration for deterministic MDPs: Algorithm 1 and Algorithm 4.

Both fit V(s) = Psi^T Phi(s) by repeating the backup
    y_i = R(s_i) + gamma * max_a V(P(s_i, a))
    Psi = argmin_Psi sum_i (y_i - Psi^T Phi(s_i))^2      (tiny ridge for conditioning)
from Psi = 0 until max|dPsi| <= tol * max(1, max|Psi|) or ``max_iter`` backups.

``FittedValueIteration`` (Algorithm 1) keeps its sample states fixed.
``FittedValueIterationTransfer`` (Algorithm 4) starts from f states sampled by a prior
policy (pi_tr, or a random policy for the no-transfer baseline) and re-samples f states
by following the greedy policy of the fitted Psi.  The start states are drawn once, so
the samples change only where the greedy policy changes.
"""
import time

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from ._validation import as_batch, check_fitted, in_unit_interval, positive, positive_int
from .features import Features
from .policies import GreedyPolicy, sample_by_policy


class FittedValueIteration:
    """Algorithm 1: FVI on a fixed set of sample states.

    Parameters
    ----------
    gamma : float in [0, 1), discount (paper: 0.8).
    features : str, a feature set name (see ``cst_ros.core.features``), or a feature map
        object with ``__call__(states) -> (..., p)`` and ``n_features``.
    tol : float, convergence threshold on the change of Psi.
    max_iter : int, cap on the number of backups.
    ridge : float, Tikhonov term of the least-squares fit (relative to the sample count).

    Attributes (after ``fit``)
    --------------------------
    psi_ : (p,) fitted parameters.   n_iter_ : backups done.   converged_ : bool.
    fit_seconds_ : wall time of the iterations [s].   delta_history_ : (n_iter_,) changes.
    """

    def __init__(self, gamma=0.8, features="quadratic", tol=1e-4, max_iter=200, ridge=1e-8):
        self.gamma = in_unit_interval("gamma", gamma)
        if isinstance(features, str):
            Features(features, ("s",))  # validates the name early
        elif not (callable(features) and hasattr(features, "n_features")):
            raise ValueError("features: expected a feature set name or a feature map object")
        self.features = features
        self.tol = positive("tol", tol)
        self.max_iter = positive_int("max_iter", max_iter)
        self.ridge = positive("ridge", ridge, allow_zero=True)
        self.psi_ = None

    def _phi(self, system):
        if isinstance(self.features, str):
            return Features.for_system(self.features, system)
        return self.features

    def _solver(self, Phi):
        """y -> Psi, the ridge least-squares fit on features Phi (m, p), by Cholesky."""
        G = Phi.T @ Phi
        G[np.diag_indices_from(G)] += self.ridge * Phi.shape[0]
        try:
            factor = cho_factor(G)
            return lambda y: cho_solve(factor, Phi.T @ y)
        except np.linalg.LinAlgError:  # rank-deficient without ridge: minimum-norm fit
            P = np.linalg.pinv(Phi)
            return lambda y: P @ y

    def _backup(self, psi, R, Phi_next, solve):
        return solve(R + self.gamma * np.max(Phi_next @ psi, axis=0))

    def _converged(self, new, old):
        delta = float(np.max(np.abs(new - old)))
        return delta, delta <= self.tol * max(1.0, float(np.max(np.abs(new))))

    def fit(self, system, states, features=None):
        """Run Algorithm 1 on ``states`` (m, d) of ``system``; returns self.

        ``features``, optional: (Phi (m, p), Phi_next (A, m, p)) of these states and their
        successors when the caller has them already (Algorithm 4's first round does).
        """
        S = as_batch("states", states, system.state_dim)
        phi = self._phi(system)
        if features is None:
            Phi, Phi_next = phi(S), phi(system.successors(S))
        else:
            Phi, Phi_next = features
            if Phi.shape != (S.shape[0], phi.n_features) or \
                    Phi_next.shape != (system.n_actions,) + Phi.shape:
                raise ValueError(f"features: expected shapes ({S.shape[0]}, {phi.n_features}) "
                                 f"and ({system.n_actions}, {S.shape[0]}, {phi.n_features})")
        R, solve = system.reward(S), self._solver(Phi)
        psi = np.zeros(phi.n_features)
        deltas, converged = [], False
        t0 = time.perf_counter()
        for _ in range(self.max_iter):
            new = self._backup(psi, R, Phi_next, solve)
            delta, converged = self._converged(new, psi)
            psi = new
            deltas.append(delta)
            if converged:
                break
        self._finish(system, phi, psi, deltas, converged, time.perf_counter() - t0, S)
        return self

    def _finish(self, system, phi, psi, deltas, converged, seconds, samples):
        self.system_, self.phi_, self.psi_ = system, phi, psi
        self.n_iter_, self.converged_ = len(deltas), bool(converged)
        self.delta_history_ = np.array(deltas)
        self.fit_seconds_ = seconds
        self.samples_ = samples

    @property
    def policy_(self):
        """The greedy policy pi = argmax_a Psi^T Phi(P(s, a)) of the fitted Psi."""
        check_fitted(self, "psi_", type(self).__name__)
        return GreedyPolicy(self.system_, self.phi_, self.psi_)

    def value(self, states):
        """V(s) = Psi^T Phi(s) for states (n, d): (n,)."""
        check_fitted(self, "psi_", type(self).__name__)
        return self.phi_(as_batch("states", states, self.system_.state_dim)) @ self.psi_


class FittedValueIterationTransfer(FittedValueIteration):
    """Algorithm 4: FVI from a prior policy's samples, re-sampled greedily until Psi settles.

    Each outer iteration fits Psi on the current f samples (the backups of Algorithm 1,
    warm-started from the previous Psi, until ``tol`` or ``max_iter``), then re-samples f
    states by following the greedy policy of that Psi from the same start states
    (line 10).  It stops when an outer iteration changes Psi by at most
    ``outer_tol * max(1, max|Psi|)``, when the greedy samples are those of the round
    before (a fixed point: converged) or of an older round (a cycle: not converged,
    ``cycle_length_`` says how long), or after ``max_outer`` rounds.
    One backup per re-sample, the literal reading, makes Psi cycle with the samples on
    these tasks instead of converging (measured; see README).

    Parameters are those of ``FittedValueIteration`` plus
    rollout_length : int, L states per roll-out when sampling by a policy.
    outer_tol : float, convergence threshold of the outer (re-sampling) loop.
    max_outer : int, cap on re-sampling rounds.

    Attributes add ``n_outer_`` (re-sampling rounds), ``cycle_length_`` (0 unless the
    samples cycled), ``prior_samples_`` (the prior's f states) and ``prior_features_``
    (their Phi and their successors' Phi) to those of the base class, where ``n_iter_``
    counts all backups.
    """

    def __init__(self, gamma=0.8, features="quadratic", tol=1e-4, max_iter=200, ridge=1e-8,
                 rollout_length=20, outer_tol=1e-3, max_outer=30):
        super().__init__(gamma, features, tol, max_iter, ridge)
        self.rollout_length = positive_int("rollout_length", rollout_length)
        self.outer_tol = positive("outer_tol", outer_tol)
        self.max_outer = positive_int("max_outer", max_outer)

    def fit(self, system, prior_policy, n_samples, rng=None, starts=None, callback=None):
        """Run Algorithm 4 on ``system`` starting from ``prior_policy``; returns self.

        ``rng`` (numpy Generator) draws the start states unless ``starts`` is given.
        ``callback(outer, backups, delta, psi)``, if given, is called after every outer
        iteration (progress reports); ``delta`` is that iteration's max|dPsi|.
        """
        if not hasattr(prior_policy, "predict"):
            raise ValueError("prior_policy: expected an object with predict(states)")
        if starts is None and rng is None:
            raise ValueError("rng: a numpy Generator is needed to draw start states")
        phi = self._phi(system)
        t0 = time.perf_counter()
        S, starts = sample_by_policy(system, prior_policy, n_samples, self.rollout_length,
                                     rng=rng, starts=starts)
        Phi, Phi_next = phi(S), phi(system.successors(S))
        self.prior_samples_, self.prior_features_ = S, (Phi, Phi_next)
        psi = np.zeros(phi.n_features)
        deltas, outer_deltas, outer, converged = [], [], 0, False
        seen, cycle = {hash(S.tobytes()): (1, S)}, 0  # sample set -> (round that used it, S)
        while True:
            outer += 1
            R, solve = system.reward(S), self._solver(Phi)
            before = psi
            for _ in range(self.max_iter):
                new = self._backup(psi, R, Phi_next, solve)
                delta, done = self._converged(new, psi)
                psi = new
                deltas.append(delta)
                if done:
                    break
            outer_delta, converged = self._outer_converged(psi, before)
            outer_deltas.append(outer_delta)
            if callback is not None:
                callback(outer, len(deltas), outer_delta, psi)
            if converged or outer >= self.max_outer:
                break
            S_next, Phi_next_new, Phi_new = self._greedy_samples(system, phi, psi, starts,
                                                                 S.shape[0])
            key = hash(S_next.tobytes())
            if key in seen and np.array_equal(seen[key][1], S_next):
                # the samples of an earlier round again: the last one is a fixed point,
                # an older one a cycle that more rounds would only repeat
                cycle = outer + 1 - seen[key][0]
                converged = cycle == 1
                break
            S, Phi, Phi_next = S_next, Phi_new, Phi_next_new
            seen[key] = (outer + 1, S)
        self.n_outer_ = outer
        self.cycle_length_ = cycle
        self.outer_delta_history_ = np.array(outer_deltas)
        self._finish(system, phi, psi, deltas, converged, time.perf_counter() - t0, S)
        return self

    def _outer_converged(self, new, old):
        delta = float(np.max(np.abs(new - old)))
        return delta, delta <= self.outer_tol * max(1.0, float(np.max(np.abs(new))))

    def _greedy_samples(self, system, phi, psi, starts, f):
        """f states visited by the greedy policy of psi, with Phi of them and of all their
        successors: S (f, d), Phi_next (A, f, p), Phi (f, p).

        The roll-out computes the successors' features to act greedily; they are what
        the next fit needs, and a visited state's features are its chosen successor's.
        """
        pol = GreedyPolicy(system, phi, psi)
        L, n, d, A = self.rollout_length, starts.shape[0], system.state_dim, system.n_actions
        p = phi.n_features
        # sample order is (start, time): buffers laid out that way make the final
        # reshapes views instead of copies of the (A, f, p) features
        S, Phi = np.empty((n, L, d)), np.empty((n, L, p))
        Phi_next = np.empty((A, n, L, p))
        S[:, 0], Phi[:, 0] = starts, phi(starts)
        for t in range(L):
            actions, nxt, _ = pol.step(S[:, t], features_out=Phi_next[:, :, t])
            if t + 1 < L:
                S[:, t + 1] = nxt
                Phi[:, t + 1] = Phi_next[np.searchsorted(system.actions, actions), np.arange(n), t]
        return (S.reshape(-1, d)[:f], Phi_next.reshape(A, -1, p)[:, :f],
                Phi.reshape(-1, p)[:f])
