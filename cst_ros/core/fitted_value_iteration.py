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

A task with a transition reward r(s, a, s') or absorbing terminal states (a gymnasium
env, a user's task) is backed up as y_i = max_a r(s_i, a, s'_ia) + gamma (1 - done(s'_ia))
V(s'_ia), and its terminal states are left out of the fitted samples (their value is 0
by definition, never looked up).  The paper's four tasks keep the expression above, so
their numbers are unchanged bit for bit.

Process noise (``System.process_noise``): the backups use the model's mean successor
P(s, a) = ``system.successors`` (certainty equivalence: deterministic, and what a learned
regression model of the dynamics gives), not an average over sampled successors.  Only
where the real system is sampled — Algorithm 4's roll-outs of the prior and of the greedy
policies — is the noise drawn; its realisation is drawn once per run, like the start
states, so that the samples still change only where the greedy policy changes.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import TYPE_CHECKING

import numpy as np

from ._validation import (
    as_batch,
    check_fitted,
    in_closed_unit_interval,
    in_unit_interval,
    positive,
    positive_int,
)
from .config import SAMPLE_HANDLING, ExperimentConfig, FVIConfig, TaskConfig
from .features import Features
from .policies import (
    GreedyPolicy,
    NoiseReplay,
    greedy_delegate,
    paper_form,
    rollout,
    sample_by_policy,
    successor_rewards,
)

if TYPE_CHECKING:
    from collections.abc import Callable

    from numpy.typing import ArrayLike

    from .evaluation import Monitor
    from .features import FeatureMap
    from .policies import Policy
    from .systems import System

STOP_REASONS = ("psi", "policy", "fixed_point", "cycle", "max_outer", "diverged")
CONVERGED_REASONS = ("psi", "policy", "fixed_point")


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
    diverged_ : bool, the backups diverged: targets beyond 1e3 x r_max / (1 - gamma), or not
                finite (``psi_`` is then the last one before).
    fit_seconds_ : wall time of the iterations [s].   delta_history_ : (n_iter_,) changes.
    """

    def __init__(
        self,
        gamma: float = ExperimentConfig.gamma,
        features: str | FeatureMap = TaskConfig.features,
        tol: float = FVIConfig.tol,
        max_iter: int = FVIConfig.max_iter,
        ridge: float = 1e-8,
    ):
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
        # imported here: scipy.linalg costs ~0.2 s at start-up, and of a launch's processes
        # only the FVI nodes solve
        from scipy.linalg import cho_factor, cho_solve

        G = Phi.T @ Phi
        G[np.diag_indices_from(G)] += self.ridge * Phi.shape[0]
        try:
            factor = cho_factor(G)
            # unchecked: _backup tests the fit, so a diverging run stops with its reason
            return lambda y: cho_solve(factor, Phi.T @ y, check_finite=False)
        except np.linalg.LinAlgError:  # rank-deficient without ridge: minimum-norm fit
            P = np.linalg.pinv(Phi)
            return lambda y: P @ y

    def _backup(self, psi, R, Phi_next, solve):
        """One backup, or None when it diverged: targets beyond any value or a non-finite fit."""
        with np.errstate(over="ignore", invalid="ignore"):
            if isinstance(R, _StepRewards):  # r(s, a, s'), no value after a terminal s'
                V = np.where(R.alive, Phi_next @ psi, 0.0)
                y = np.max(R.reward + self.gamma * V, axis=0)
                r_max = np.max(np.abs(R.reward))
            else:
                y = R + self.gamma * np.max(Phi_next @ psi, axis=0)
                r_max = np.max(np.abs(R))
            # every policy's value lies within r_max / (1 - gamma); a fit's targets a thousand
            # times beyond it only grow on (measured: 1e37 after 600 backups, finite)
            if not np.max(np.abs(y)) <= 1e3 * (r_max / (1.0 - self.gamma) + 1.0):
                return None
            new = solve(y)
        return new if np.all(np.isfinite(new)) else None

    def _converged(self, new, old):
        delta = float(np.max(np.abs(new - old)))
        return delta, delta <= self.tol * max(1.0, float(np.max(np.abs(new))))

    def _iterate(self, psi, R, Phi_next, solve, deltas):
        """Backups from ``psi`` until converged or ``max_iter``; each max|dPsi| is appended
        to ``deltas``.  Returns (psi, converged)."""
        for _ in range(self.max_iter):
            new = self._backup(psi, R, Phi_next, solve)
            if new is None:
                # least-squares FVI is no contraction: on some feature sets and samples the
                # backups grow without bound; stop at the last sane Psi and say so
                self.diverged_ = True
                return psi, False
            delta, converged = self._converged(new, psi)
            psi = new
            deltas.append(delta)
            if converged:
                return psi, True
        return psi, False

    def fit(
        self,
        system: System,
        states: ArrayLike,
        features: tuple[np.ndarray, np.ndarray] | None = None,
        rewards: object = None,
    ) -> FittedValueIteration:
        """Run Algorithm 1 on ``states`` (m, d) of ``system``; returns self.

        ``features``, optional: (Phi (m, p), Phi_next (A, m, p)) of these states and their
        successors when the caller has them already (Algorithm 4's first round does), with
        ``rewards`` their backup rewards (Algorithm 4's ``prior_rewards_``; needed with
        ``features`` on a task with a transition reward or terminal states, which must not
        be among ``states``).  Without ``features`` terminal states are left out.
        """
        S = as_batch("states", states, system.state_dim)
        phi = self._phi(system)
        if features is None:
            S = _non_terminal(system, S, "states")
            succ = system.successors(S)
            Phi, Phi_next = phi(S), phi(succ)
            R = _rewards(system, S, succ)
        else:
            Phi, Phi_next = features
            if (
                Phi.shape != (S.shape[0], phi.n_features)
                or Phi_next.shape != (system.n_actions,) + Phi.shape
            ):
                raise ValueError(
                    f"features: expected shapes ({S.shape[0]}, {phi.n_features}) "
                    f"and ({system.n_actions}, {S.shape[0]}, {phi.n_features})"
                )
            if rewards is None and not paper_form(system):
                raise ValueError(
                    f"rewards: {system.kind} has a transition reward or terminal states; "
                    f"pass the rewards that go with the features"
                )
            R = system.reward(S) if rewards is None else rewards
        solve = self._solver(Phi)
        deltas = []
        self.diverged_ = False
        t0 = time.perf_counter()
        psi, converged = self._iterate(np.zeros(phi.n_features), R, Phi_next, solve, deltas)
        self._finish(system, phi, psi, deltas, converged, time.perf_counter() - t0, S)
        return self

    def _finish(self, system, phi, psi, deltas, converged, seconds, samples):
        self.system_, self.phi_, self.psi_ = system, phi, psi
        self.n_iter_, self.converged_ = len(deltas), bool(converged)
        self.delta_history_ = np.array(deltas)
        self.fit_seconds_ = seconds
        self.samples_ = samples

    @property
    def policy_(self) -> GreedyPolicy:
        """The greedy policy pi = argmax_a Psi^T Phi(P(s, a)) of the fitted Psi."""
        check_fitted(self, "psi_", type(self).__name__)
        return GreedyPolicy(self.system_, self.phi_, self.psi_, self.gamma)

    def value(self, states: ArrayLike) -> np.ndarray:
        """V(s) = Psi^T Phi(s) for states (n, d): (n,)."""
        check_fitted(self, "psi_", type(self).__name__)
        return self.phi_(as_batch("states", states, self.system_.state_dim)) @ self.psi_


class FittedValueIterationTransfer(FittedValueIteration):
    """Algorithm 4: FVI from a prior's samples, re-sampled greedily until the policy settles.

    Each outer iteration (round) fits Psi on the current samples (the backups of
    Algorithm 1, warm-started from the previous Psi, until ``tol`` or ``max_iter``), then
    samples f states by following the greedy policy of that Psi from the same start
    states (line 10).  ``sample_handling`` says what the next round fits on:

    ``replace``     the new f states only (the paper's literal reading);
    ``accumulate``  the union of the samples of every round so far (duplicates once).

    A run stops for one of ``STOP_REASONS`` (``stop_reason_``):

    ``psi``          a round changed Psi by at most ``outer_tol * max(1, max|Psi|)``;
    ``policy``       the policy test: for ``patience`` consecutive rounds the share of
                     greedy actions that changed on the monitor's states was at most
                     ``policy_tol`` or the monitor's reward moved by at most
                     ``reward_tol`` from the round before (needs a ``monitor``; off when
                     both are None): the policy, or what it achieves, stopped changing;
    ``fixed_point``  the new samples are those already fitted, and fitted to convergence
                     (converged);
    ``cycle``        the samples of an older round came back after a converged fit
                     (``replace`` only; more rounds would only repeat them;
                     ``cycle_length_`` says how long);
    ``max_outer``    the cap on rounds.
    ``diverged``     a round's backups diverged (least-squares FVI is no contraction;
                     ``psi_`` is the last one before): more samples, other features or a
                     smaller ``gamma`` are the usual cures.

    One backup per re-sample, the literal reading, makes Psi cycle with the samples on
    these tasks instead of converging (measured; docs/decisions.md, "Algorithm 4's loop").
    On the cart-pole the greedy policy settles in 2-3 rounds while Psi keeps jittering by a
    few per cent (a few bang-bang flips move many roll-outs), so the Psi test alone never
    fires there: the policy test stops on what matters, the policy.

    Parameters are those of ``FittedValueIteration`` plus
    rollout_length : int, L states per roll-out when sampling by a policy.
    outer_tol : float, Psi threshold of the outer loop.
    max_outer : int, cap on rounds.
    sample_handling : {'replace', 'accumulate'}.
    policy_tol : float in [0, 1] or None, share of changed greedy actions.
    reward_tol : float >= 0 or None, reward units of the monitor.
    patience : int, consecutive settled rounds that stop the run.

    Attributes add ``n_outer_`` (rounds), ``stop_reason_``, ``cycle_length_``,
    ``prior_samples_`` (the prior's f states), ``prior_features_`` (their Phi and their
    successors' Phi), ``prior_seconds_`` (sampling them), ``outer_delta_history_`` and
    ``history_`` (one dict per round: ``round``, ``seconds`` since the start, sampling
    by the prior included and monitoring excluded, ``backups``, ``delta``, ``samples``,
    and with a monitor ``monitor_reward`` and ``changed_share``) to those of the base
    class, where ``n_iter_`` counts all backups and ``fit_seconds_`` is the whole run
    without monitoring (``monitor_seconds_``).
    """

    def __init__(
        self,
        gamma: float = ExperimentConfig.gamma,
        features: str | FeatureMap = TaskConfig.features,
        tol: float = FVIConfig.tol,
        max_iter: int = FVIConfig.max_iter,
        ridge: float = 1e-8,
        rollout_length: int = FVIConfig.rollout_length,
        outer_tol: float = FVIConfig.outer_tol,
        max_outer: int = FVIConfig.max_outer,
        sample_handling: str = FVIConfig.sample_handling,
        policy_tol: float | None = None,
        reward_tol: float | None = None,
        patience: int = FVIConfig.patience,
    ):
        super().__init__(gamma, features, tol, max_iter, ridge)
        self.rollout_length = positive_int("rollout_length", rollout_length)
        self.outer_tol = positive("outer_tol", outer_tol)
        self.max_outer = positive_int("max_outer", max_outer)
        if sample_handling not in SAMPLE_HANDLING:
            raise ValueError(
                f"sample_handling: expected one of {SAMPLE_HANDLING}, got {sample_handling!r}"
            )
        self.sample_handling = sample_handling
        self.policy_tol = (
            None if policy_tol is None else in_closed_unit_interval("policy_tol", policy_tol)
        )
        self.reward_tol = (
            None if reward_tol is None else positive("reward_tol", reward_tol, allow_zero=True)
        )
        self.patience = positive_int("patience", patience)

    def fit(
        self,
        system: System,
        prior_policy: Policy,
        n_samples: int,
        rng: np.random.Generator | None = None,
        starts: ArrayLike | None = None,
        callback: Callable[[int, int, float, np.ndarray], None] | None = None,
        initial_samples: ArrayLike | None = None,
        monitor: Monitor | None = None,
        noise_rng: np.random.Generator | None = None,
    ) -> FittedValueIterationTransfer:
        """Run Algorithm 4 on ``system`` starting from ``prior_policy``; returns self.

        ``rng`` (numpy Generator) draws the start states unless ``starts`` is given.
        ``initial_samples`` (f, d), if given, are the first round's samples instead of the
        prior's roll-outs (Algorithm 1, line 1: uniform states); ``prior_policy`` is then
        unused and may be None.
        ``monitor`` (``cst_ros.core.evaluation.Monitor``) evaluates every round's greedy
        policy on fixed states (its cost is not counted in the run's seconds).
        ``callback(outer, backups, delta, psi)``, if given, is called after every round
        (progress reports); ``delta`` is that round's max|dPsi|.
        ``noise_rng`` (numpy Generator), needed only when ``system`` has process noise:
        one seed drawn from it fixes the noise of every roll-out step (the same for the
        prior's roll-outs and every round's greedy ones); without noise it is not touched.
        The backups use the mean model ``system.successors`` (certainty equivalence).
        """
        if initial_samples is None and not hasattr(prior_policy, "predict"):
            raise ValueError("prior_policy: expected an object with predict(states)")
        if starts is None and rng is None:
            raise ValueError("rng: a numpy Generator is needed to draw start states")
        if monitor is None and self.policy_test:
            raise ValueError("monitor: the policy test (policy_tol/reward_tol) needs a monitor")
        phi = self._phi(system)
        f = positive_int("n_samples", n_samples)
        self._noise = NoiseReplay(system, noise_rng, "noise_rng")
        clock = _Clock()
        if initial_samples is None:
            S, starts = sample_by_policy(
                system,
                prior_policy,
                f,
                self.rollout_length,
                rng=rng,
                starts=starts,
                noise_rng=self._noise(),
            )
        else:
            S = as_batch("initial_samples", initial_samples, system.state_dim)
            if starts is None:
                starts = system.sample_states(rng, -(-S.shape[0] // self.rollout_length))
            f = S.shape[0]
        self.prior_seconds_ = clock.elapsed()
        if paper_form(system):
            Phi, Phi_next = phi(S), phi(system.successors(S))
            R = system.reward(S)
        else:
            S = _non_terminal(system, S, "the prior's samples")
            succ = system.successors(S)
            Phi, Phi_next, R = phi(S), phi(succ), _rewards(system, S, succ)
        self.prior_samples_, self.prior_features_ = S, (Phi, Phi_next)
        self.prior_rewards_ = R
        psi = np.zeros(phi.n_features)
        deltas, history, outer = [], [], 0
        seen, cycle = {_key(S): (1, S)}, 0  # replace: sample set -> (round that used it, S)
        known = _RowSet(S) if self.sample_handling == "accumulate" else None
        settled, last_reward, last_actions, reason = 0, None, None, None
        solve = None  # the factorised fit of the current samples (kept while they stay)
        self.diverged_ = False
        while True:
            outer += 1
            if solve is None:
                solve = self._solver(Phi)
            before = psi
            psi, done = self._iterate(psi, R, Phi_next, solve, deltas)
            outer_delta, psi_settled = self._outer_converged(psi, before)
            entry = {
                "round": outer,
                "seconds": clock.elapsed(),
                "backups": len(deltas),
                "delta": outer_delta,
                "samples": int(S.shape[0]),
            }
            if monitor is not None:
                with clock.paused():
                    reward, actions = monitor(GreedyPolicy(system, phi, psi, self.gamma))
                changed = (
                    1.0 if last_actions is None else float(np.mean(_differ(actions, last_actions)))
                )
                entry.update(monitor_reward=reward, changed_share=changed)
                quiet = last_actions is not None and (
                    (self.policy_tol is not None and changed <= self.policy_tol)
                    or (
                        self.reward_tol is not None
                        and abs(reward - last_reward) <= self.reward_tol
                    )
                )
                settled = settled + 1 if quiet else 0
                last_reward, last_actions = reward, actions
            history.append(entry)
            if callback is not None:
                callback(outer, len(deltas), outer_delta, psi)
            if self.diverged_:
                reason = "diverged"
            elif psi_settled:
                reason = "psi"
            elif settled >= self.patience:  # counts only while the policy test is on
                reason = "policy"
            elif outer >= self.max_outer:
                reason = "max_outer"
            if reason:
                break
            S_new, Phi_next_new, Phi_new, R_new = self._greedy_samples(system, phi, psi, starts, f)
            # the same samples again are a fixed point only if this round's fit converged:
            # otherwise the next round continues the backups on them
            if known is not None:
                fresh = known.add(S_new)
                if not fresh.any():
                    if done:
                        reason = "fixed_point"
                        break
                    continue
                S = np.concatenate([S, S_new[fresh]])
                Phi = np.concatenate([Phi, Phi_new[fresh]])
                Phi_next = np.concatenate([Phi_next, Phi_next_new[:, fresh]], axis=1)
                if R_new is None:  # the paper's form: R(s) of the fresh states
                    R = np.concatenate([R, system.reward(S_new[fresh])])
                else:
                    R = R.join(R_new.take(fresh))
                solve = None
                continue
            key = _key(S_new)
            if done and key in seen and np.array_equal(seen[key][1], S_new):
                # the samples of an earlier round again: the last one is a fixed point,
                # an older one a cycle that more rounds would only repeat
                cycle = outer + 1 - seen[key][0]
                reason = "fixed_point" if cycle == 1 else "cycle"
                break
            R = system.reward(S_new) if R_new is None else R_new
            S, Phi, Phi_next = S_new, Phi_new, Phi_next_new
            solve = None
            seen[key] = (outer + 1, S)
        self.n_outer_ = outer
        self.stop_reason_ = reason
        self.cycle_length_ = cycle
        self.history_ = history
        self.monitor_seconds_ = clock.paused_seconds
        self.outer_delta_history_ = np.array([h["delta"] for h in history])
        self._finish(system, phi, psi, deltas, reason in CONVERGED_REASONS, clock.elapsed(), S)
        return self

    @property
    def policy_test(self) -> bool:
        """Whether the policy test is on (it needs a monitor)."""
        return self.policy_tol is not None or self.reward_tol is not None

    def _outer_converged(self, new, old):
        delta = float(np.max(np.abs(new - old)))
        return delta, delta <= self.outer_tol * max(1.0, float(np.max(np.abs(new))))

    def _greedy_samples(self, system, phi, psi, starts, f):
        """f states visited by the greedy policy of psi, with Phi of them and of all their
        successors and their backup rewards: S (f, d), Phi_next (A, f, p), Phi (f, p),
        rewards (None for the paper's form: R(S) is computed where it is needed).

        The roll-out computes the successors' features to act greedily; they are what
        the next fit needs, and a visited state's features are its chosen successor's.
        """
        if not paper_form(system):
            return self._greedy_samples_general(system, phi, psi, starts, f)
        pol = GreedyPolicy(system, phi, psi)
        L, n, d, A = self.rollout_length, starts.shape[0], system.state_dim, system.n_actions
        p = phi.n_features
        # sample order is (start, time): buffers laid out that way make the final
        # reshapes views instead of copies of the (A, f, p) features
        S, Phi = np.empty((n, L, d)), np.empty((n, L, p))
        Phi_next = np.empty((A, n, L, p))
        S[:, 0], Phi[:, 0] = starts, phi(starts)
        noise = self._noise()
        delegate = greedy_delegate(system, pol, L - 1)  # None with noise
        out = None if delegate is None else delegate(pol, starts, L - 1, successors=True)
        if out is not None:
            # rolled out where the model is (the graph's simulator: one request, not one
            # per step); Phi of the same successors in the same per-step batches as the
            # loop below: the same bits as stepping here
            states, actions, succ = out
            S[:] = states.transpose(1, 0, 2)
            for t in range(L):
                Phi_next[:, :, t] = phi(np.ascontiguousarray(succ[t]))
                if t + 1 < L:
                    chosen = np.searchsorted(system.actions, actions[t])
                    Phi[:, t + 1] = Phi_next[chosen, np.arange(n), t]
        else:
            for t in range(L):
                actions, nxt, _ = pol.step(S[:, t], features_out=Phi_next[:, :, t])
                if t + 1 < L and noise is not None:  # the visited state is a noisy sample
                    S[:, t + 1] = system.add_noise(nxt, noise)
                    Phi[:, t + 1] = phi(S[:, t + 1])
                elif t + 1 < L:
                    S[:, t + 1] = nxt
                    chosen = np.searchsorted(system.actions, actions)
                    Phi[:, t + 1] = Phi_next[chosen, np.arange(n), t]
        return (
            S.reshape(-1, d)[:f],
            Phi_next.reshape(A, -1, p)[:, :f],
            Phi.reshape(-1, p)[:f],
            None,
        )

    def _greedy_samples_general(self, system, phi, psi, starts, f):
        # a roll-out that stops at terminal states, then the fit's terms of the f visited
        # states that are not terminal (successors once more: simple, and a small cost
        # against the backups)
        pol = GreedyPolicy(system, phi, psi, self.gamma)
        states, _ = rollout(system, pol, starts, self.rollout_length - 1, rng=self._noise())
        S = states.transpose(1, 0, 2).reshape(-1, system.state_dim)[:f]
        S = _non_terminal(system, S, "the greedy samples")
        succ = system.successors(S)
        return S, phi(succ), phi(S), _rewards(system, S, succ)


class _StepRewards:
    """The backup rewards of a task with a transition reward or terminal states:
    r(s_i, a, s'_ia) and whether s'_ia is not terminal, both (A, m)."""

    def __init__(self, reward, alive):
        self.reward, self.alive = reward, alive

    def take(self, mask):
        return _StepRewards(self.reward[:, mask], self.alive[:, mask])

    def join(self, other):
        return _StepRewards(
            np.concatenate([self.reward, other.reward], axis=1),
            np.concatenate([self.alive, other.alive], axis=1),
        )


def _rewards(system, S, succ):
    """The backup rewards of samples S (m, d) with successors (A, m, d): R(S) (m,) for the
    paper's form, else a ``_StepRewards``."""
    if paper_form(system):
        return system.reward(S)
    return _StepRewards(*successor_rewards(system, S, succ))


def _non_terminal(system, S, what):
    """The rows of S that are not terminal states (all of them for a task without)."""
    if not getattr(system, "episodic", False):
        return S
    keep = ~np.asarray(system.terminal(S), dtype=bool)
    if not keep.any():
        raise ValueError(f"{what}: every one of the {S.shape[0]} states is terminal")
    return S[keep]


def _differ(a, b):
    """Where two action arrays differ (NaN, no action after a terminal state, equals NaN)."""
    return ~((a == b) | (np.isnan(a) & np.isnan(b)))


class _Clock:
    """Wall seconds since creation, less the time spent inside ``paused()``."""

    def __init__(self):
        self._t0, self._paused = time.perf_counter(), 0.0

    def elapsed(self):
        return time.perf_counter() - self._t0 - self._paused

    @property
    def paused_seconds(self):
        return self._paused

    @contextmanager
    def paused(self):
        t = time.perf_counter()
        try:
            yield
        finally:
            self._paused += time.perf_counter() - t


def _rows(S):
    """(n,) byte-string view of the rows of S (n, d): exact row identity, vectorised."""
    S = np.ascontiguousarray(S)
    return S.view(np.dtype((np.void, S.dtype.itemsize * S.shape[1]))).ravel()


def _key(S):
    return hash(S.tobytes())


class _RowSet:
    """The distinct sample states seen so far (``accumulate``)."""

    def __init__(self, S):
        self._rows = np.unique(_rows(S))

    def add(self, S):
        """Mask (n,) of the rows of S that are new (first occurrence only); adds them."""
        rows = _rows(S)
        fresh = ~np.isin(rows, self._rows)
        first = np.zeros(rows.size, dtype=bool)
        first[np.unique(rows, return_index=True)[1]] = True
        fresh &= first
        self._rows = np.union1d(self._rows, rows[fresh])
        return fresh
