"""A target task known only from data: its dynamics learned from recorded transitions.

``LearnedDynamics`` estimates s' = P(s, a) from transitions <s, a, s'> (what the
simulator nodes publish and a bag records): one locally weighted regression
(``lwr.LocallyWeightedRegression``, KD-tree, local affine models) per action of the
finite action set.  Like chi it is angle-aware: an angle enters the inputs as
(cos, sin), so that states on both sides of the +-pi seam are neighbours, and the output
is the change s' - s with angle differences wrapped to [-pi, pi); a prediction is
s + change, wrapped.  For a linear system the change is affine in s per action, which
the local affine models reproduce up to the small ridge.

``LearnedSystem`` wraps a known task around the model: its ``step`` and ``successors``
come from the model, everything else — the reward R(s), the action set, the state
names and box, ``sample_states`` — is the known task's.  Only the dynamics are learned;
the reward function is given.  Algorithms 1, 3 and 4 and the greedy policies run on it
unchanged (``experiment.run_arm(..., model=...)``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ._validation import as_batch, as_vector, check_fitted, positive, positive_int
from .lwr import LocallyWeightedRegression
from .state_space import wrap_angles

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from .state_space import StateSpace
    from .systems import System

_ACTION_ATOL = 1e-9  # recorded actions must be values of the action set up to rounding


class LearnedDynamics:
    """s' = P^(s, a) from transitions: one LWR of the wrapped change s' - s per action.

    Parameters
    ----------
    space : StateSpace of the task (state and angle names; the subspace is unused).
    actions : (A,) the task's action set; every transition's action must be one of them.
    n_neighbors, bandwidth, ridge : of each action's ``LocallyWeightedRegression``
        (inputs standardised: the embedded state in mixed units).

    Attributes (after ``fit``)
    --------------------------
    n_transitions_ : (A,) transitions per action.   models_ : the A fitted regressions.
    """

    def __init__(
        self,
        space: StateSpace,
        actions: ArrayLike,
        n_neighbors: int = 16,
        bandwidth: float | None = None,
        ridge: float = 1e-6,
    ):
        self.space = space
        self.actions = np.sort(as_vector("actions", actions))
        if np.unique(self.actions).size != self.actions.size:
            raise ValueError(f"actions: values must be distinct, got {self.actions.tolist()}")
        self.n_neighbors = positive_int("n_neighbors", n_neighbors)
        self.bandwidth = None if bandwidth is None else positive("bandwidth", bandwidth)
        self.ridge = positive("ridge", ridge, allow_zero=True)
        self._angles = np.array([space.state_names.index(n) for n in space.angle_names], int)
        self.models_ = None
        self.last_error_ = None

    @classmethod
    def for_system(cls, system: System, **kwargs: Any) -> LearnedDynamics:
        """An unfitted model for the states and actions of ``system``."""
        return cls(system.space(), system.actions, **kwargs)

    @property
    def state_dim(self) -> int:
        return self.space.dim

    # -- helpers --------------------------------------------------------------------
    def _wrap(self, s):
        return wrap_angles(s, self._angles)

    def _codes(self, name, actions, n):
        """Index (n,) into ``self.actions`` of each action; ValueError naming a stranger."""
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim == 0:
            a = np.full(n, float(a))
        if a.shape != (n,):
            raise ValueError(f"{name}: expected shape ({n},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN/inf")
        idx = np.clip(np.searchsorted(self.actions, a), 0, self.actions.size - 1)
        lower = np.maximum(idx - 1, 0)
        closer = np.abs(self.actions[lower] - a) < np.abs(self.actions[idx] - a)
        idx = np.where(closer, lower, idx)
        bad = np.abs(self.actions[idx] - a) > _ACTION_ATOL * np.maximum(1.0, np.abs(a))
        if bad.any():
            raise ValueError(
                f"{name}: {int(bad.sum())} action(s) not in the action set "
                f"{self.actions.tolist()}, e.g. {float(a[bad][0])!r}"
            )
        return idx

    def _pair(self, S, A, S_next=None, allow_empty=False):
        S = as_batch("S", S, self.state_dim, allow_empty=allow_empty)
        codes = self._codes("A", A, S.shape[0])
        if S_next is None:
            return S, codes
        S_next = as_batch("S_next", S_next, self.state_dim, allow_empty=allow_empty)
        if S_next.shape[0] != S.shape[0]:
            raise ValueError(
                f"S_next: expected {S.shape[0]} rows to match S, got {S_next.shape[0]}"
            )
        return S, codes, S_next

    # -- estimator --------------------------------------------------------------------
    def fit(self, S: ArrayLike, A: ArrayLike, S_next: ArrayLike) -> LearnedDynamics:
        """Learn from transitions: S (n, d) states, A (n,) actions, S_next (n, d)."""
        S, codes, S_next = self._pair(S, A, S_next)
        counts = np.bincount(codes, minlength=self.actions.size)
        if np.any(counts == 0):
            missing = self.actions[counts == 0].tolist()
            raise ValueError(f"A: no transitions for action(s) {missing}; every action needs some")
        X = self.space.embed(S)
        Y = self.space.difference(S_next, S)
        self.models_ = [
            LocallyWeightedRegression(self.n_neighbors, self.bandwidth, self.ridge).fit(
                X[codes == j], Y[codes == j]
            )
            for j in range(self.actions.size)
        ]
        self.n_transitions_ = counts
        self.last_error_ = None
        return self

    def predict(self, S: ArrayLike, A: ArrayLike) -> np.ndarray:
        """Predicted successors of states S (n, d) under actions A (n,): (n, d)."""
        check_fitted(self, "models_", "LearnedDynamics")
        S, codes = self._pair(S, A, allow_empty=True)
        X = self.space.embed(S) if S.shape[0] else np.empty((0, self.models_[0].n_inputs))
        out = np.empty_like(S)
        for j in np.unique(codes):  # a loop over the A actions, not the samples
            rows = codes == j
            out[rows] = S[rows] + self.models_[j].predict(X[rows])
        return self._wrap(out)

    def successors(self, S: ArrayLike) -> np.ndarray:
        """Predicted successors for every action: (A, n, d), row a uses ``actions[a]``."""
        check_fitted(self, "models_", "LearnedDynamics")
        S = as_batch("states", S, self.state_dim)
        X = self.space.embed(S)
        out = np.stack([S + m.predict(X) for m in self.models_])
        return self._wrap(out)

    def one_step_error(self, S: ArrayLike, A: ArrayLike, S_next: ArrayLike) -> np.ndarray:
        """RMSE per state variable of the one-step prediction on transitions (held-out
        ones for a fair number): (d,) in the state's units, angle errors wrapped."""
        S, codes, S_next = self._pair(S, A, S_next)
        err = self.space.difference(self.predict(S, self.actions[codes]), S_next)
        rmse = np.sqrt(np.mean(err**2, axis=0))
        self.last_error_ = rmse
        return rmse

    def diagnostics(self) -> dict[str, Any]:
        """A JSON-able summary: transitions per action, LWR settings, and the last
        ``one_step_error`` per state variable (None before one was measured)."""
        check_fitted(self, "models_", "LearnedDynamics")
        names = self.space.state_names
        return {
            "state_names": list(names),
            "actions": self.actions.tolist(),
            "n_transitions": int(self.n_transitions_.sum()),
            "transitions_per_action": self.n_transitions_.tolist(),
            "n_neighbors": self.n_neighbors,
            "bandwidth": self.bandwidth,
            "ridge": self.ridge,
            "n_inputs": self.models_[0].n_inputs,
            "one_step_rmse": (
                None
                if self.last_error_ is None
                else dict(zip(names, self.last_error_.tolist(), strict=True))
            ),
        }


class LearnedSystem:
    """A known task whose dynamics are a learned model: a drop-in ``System`` for planning.

    ``step`` and ``successors`` are ``model``'s predictions; the reward (R(s) or r(s, a,
    s')), the terminal test, the action set, the state names, units and box, the start
    distributions, ``space`` and the other descriptive attributes are ``base_system``'s.
    The reward function is given (the task is known), only the dynamics are learned.  The
    model is a mean model: the system has no process noise (``noisy`` is False), whatever
    the data's noise was.

    Parameters
    ----------
    base_system : System, the known task (its dynamics are not used).
    model : a fitted ``LearnedDynamics`` of the same states and actions.
    """

    _DELEGATED = frozenset(
        (
            "kind",
            "state_names",
            "state_units",
            "angle_names",
            "action_name",
            "action_unit",
            "reward_text",
            "joints",
            "actuated_joint",
            "unobserved",
            "derive_unobserved",
            "actions",
            "dt",
            "substeps",
            "state_low",
            "state_high",
            "state_dim",
            "n_actions",
            "space",
            "index_of",
            "sample_states",
            "sample_start_states",
            "reward",
            "transition_reward",
            "terminal",
            "state_reward",
            "episodic",
            "score_metric",
            "max_episode_steps",
            "energy",
            "params",
        )
    )

    def __init__(self, base_system: System, model: LearnedDynamics):
        check_fitted(model, "models_", "LearnedDynamics")
        if model.state_dim != base_system.state_dim or not np.array_equal(
            model.actions, base_system.actions
        ):
            raise ValueError(
                f"model: its states ({model.state_dim}) and actions {model.actions.tolist()} "
                f"must be the task's ({base_system.state_dim}, {base_system.actions.tolist()})"
            )
        if tuple(model.space.angle_names) != tuple(base_system.angle_names):
            raise ValueError("model: its angle variables must be the task's")
        self.base = base_system
        self.model = model
        self.process_noise = np.zeros(base_system.state_dim)

    def __getattr__(self, name: str) -> Any:
        base = self.__dict__.get("base")  # absent while unpickling
        if base is not None and name in LearnedSystem._DELEGATED:
            return getattr(base, name)
        raise AttributeError(f"{type(self).__name__} has no attribute {name!r}")

    noisy = False

    def add_noise(self, successors: ArrayLike, rng: np.random.Generator | None) -> np.ndarray:
        """No process noise on a mean model: ``successors`` unchanged."""
        return successors

    def step(self, states: ArrayLike, actions: ArrayLike) -> np.ndarray:
        """Predicted successors (n, d) of states (n, d) under actions (n,) or a scalar,
        which must be values of the action set."""
        return self.model.predict(states, actions)

    def sample_step(
        self, states: ArrayLike, actions: ArrayLike, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        """``step``: the learned model is deterministic."""
        return self.step(states, actions)

    def successors(self, states: ArrayLike) -> np.ndarray:
        """Predicted successors for every action: (n_actions, n, d)."""
        return self.model.successors(states)

    def sample_transitions(
        self, rng: np.random.Generator, n: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n`` random transitions of the model (states uniform in the box, actions
        uniform): s (n, d), a (n,), s' (n, d)."""
        s = self.sample_states(rng, n)
        a = self.actions[rng.integers(self.n_actions, size=s.shape[0])]
        return s, a, self.step(s, a)

    def describe(self) -> dict[str, Any]:
        """The known task's description with ``dynamics: learned`` and the model's
        diagnostics."""
        return {**self.base.describe(), "dynamics": "learned", "model": self.model.diagnostics()}
