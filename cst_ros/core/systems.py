"""The task contract (``System``) and the paper's four control tasks (Section 6).

``System`` is what every task is, in code: the paper's four below, a user's own subclass
named by ``package.module:Class`` or an entry point, and a gymnasium environment
(``cst_ros.core.gym_tasks``); ``cst_ros.core.tasks`` turns a ``system.kind`` into one and
checks the contract (docs/tasks.md).

Every system maps a batch of states (n, d) and actions (n,) to successors with a fixed
control step ``dt`` [s]: the linear mass systems exactly (zero-order-hold matrix
exponential), the pendulum and cart-pole by classical RK4 on ``substeps`` sub-steps.  The
paper's reward R(s) depends on the state only (Section 3.1) and its tasks never end; a
task may instead give a transition reward r(s, a, s') and absorbing terminal states.
Physical parameters come from ``config/*.yaml``; the defaults here are the documented
choices (docs/decisions.md, "Physical parameters").

State layouts (units):

=================  ==========================================  ============  ==========
system             state                                       action        A
=================  ==========================================  ============  ==========
single_mass        x1 [m], v1 [m/s]                            force [N]     {-15,0,15}
double_mass        x1 [m], v1 [m/s], x2 [m], v2 [m/s]          force [N]     {-15,-10,0,10,15}
inverted_pendulum  theta [rad], omega [rad/s]                  torque [N m]  {-15,-1,0,1,15}
cartpole           theta [rad], omega [rad/s], x [m], xdot [m/s]  force [N]   {-10,10}
=================  ==========================================  ============  ==========

Angles are wrapped to [-pi, pi) with theta = 0 upright.

Process noise: every system has ``process_noise``, a Gaussian standard deviation per
state variable in the state's units (default 0: the paper's deterministic tasks).  ``step``
and ``successors`` stay the deterministic mean model P(s, a); ``sample_step``,
``add_noise`` and ``sample_transitions`` sample the real system s' = P(s, a) + e.
"""

from __future__ import annotations

import inspect
from typing import TYPE_CHECKING, Any

import numpy as np

from ._validation import as_batch, as_vector, positive, positive_int
from .state_space import StateSpace, wrap_angles

if TYPE_CHECKING:
    from collections.abc import Sequence

    from numpy.typing import ArrayLike

# What evaluation reports as a task's headline ("score") metric (core/evaluation.py).
SCORE_METRICS = ("final_reward", "mean_reward", "return")


class System:
    """The task contract: a batched, deterministic (mean) model with a reward.

    Required of a subclass (docs/tasks.md has a worked example):

    - ``state_names`` (class attribute): the d state variables, in the state's order;
    - a constructor whose every parameter has a default of a ROS parameter type (bool,
      int, float, str, or a non-empty list of one of them), that passes ``actions``,
      ``dt``, ``substeps``, ``state_low``, ``state_high`` (and ``process_noise``) to
      ``System.__init__`` and stores every other argument as an attribute of the same
      name (``params()`` rebuilds the system from them);
    - the dynamics: ``derivatives(x, u)`` (continuous time, integrated by RK4 over
      ``substeps``) or ``dynamics(states, actions)`` (one control step);
    - the reward: ``reward(states)`` (R(s), the paper's) or
      ``transition_reward(states, actions, next_states)`` (r(s, a, s')).

    Optional: ``state_units``, ``angle_names`` (wrapped to [-pi, pi) after an RK4 step,
    seen as (cos, sin) by chi and the features), ``action_name``, ``action_unit``,
    ``reward_text``, ``terminal(states)`` (absorbing states: no reward and no value after
    one), ``constrain(x)`` (hard limits after every RK4 sub-step), ``score_metric`` (what
    evaluation reports first), ``max_episode_steps`` (an episodic task's evaluation
    horizon) and ``sample_start_states(rng, n)`` (its evaluation start distribution;
    default: uniform in the box).

    The sensor_msgs/JointState view (required, checked by ``core.tasks``): ``joints``, the
    (joint name, position variable, velocity variable) triples a robot reports, and
    ``actuated_joint``, the one ``commands`` drive.  Every state variable is in a joint,
    or in ``unobserved``: (variable, how) pairs for the ones the robot does not report,
    ``how`` a float (that constant value) or ``"derived"`` (``derive_unobserved`` computes
    it from the reported ones and the applied command).
    """

    kind = "system"
    state_names = ()
    state_units = ()
    angle_names = ()
    action_name = "force"
    action_unit = "N"
    reward_text = ""
    # sensor_msgs/JointState view: (joint name, position variable, velocity variable)
    joints = ()
    actuated_joint = ""
    # the state variables the view does not report: (variable, constant value or "derived")
    unobserved = ()
    score_metric = "final_reward"
    max_episode_steps = None

    def __init__(
        self,
        actions: ArrayLike,
        dt: float,
        substeps: int,
        state_low: ArrayLike,
        state_high: ArrayLike,
        process_noise: ArrayLike | None = None,
    ):
        self.actions = np.sort(as_vector("actions", actions))
        if np.unique(self.actions).size != self.actions.size:
            raise ValueError(f"actions: values must be distinct, got {self.actions.tolist()}")
        self.dt = positive("dt", dt)
        self.substeps = positive_int("substeps", substeps)
        d = len(self.state_names)
        self.state_low = as_vector("state_low", state_low, d)
        self.state_high = as_vector("state_high", state_high, d)
        if np.any(self.state_high <= self.state_low):
            raise ValueError("state_high: every entry must exceed state_low")
        if process_noise is None:
            process_noise = np.zeros(d)
        self.process_noise = as_vector("process_noise", process_noise, d)
        if np.any(self.process_noise < 0):
            raise ValueError(
                f"process_noise: every entry must be >= 0 (a standard deviation per state "
                f"variable), got {self.process_noise.tolist()}"
            )
        self._noisy_cols = np.flatnonzero(self.process_noise > 0)
        self._angles = np.array([self.state_names.index(n) for n in self.angle_names], dtype=int)

    @classmethod
    def parameter_defaults(cls) -> dict[str, Any]:
        """The constructor's parameters and their defaults: what a config's ``system``
        section and the nodes' ``<role>.system.*`` parameters may set."""
        return {
            name: p.default
            for name, p in inspect.signature(cls.__init__).parameters.items()
            if name != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
        }

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def n_actions(self) -> int:
        return self.actions.size

    @property
    def noisy(self) -> bool:
        """Whether the system has process noise (any ``process_noise`` entry > 0)."""
        return self._noisy_cols.size > 0

    @property
    def state_reward(self) -> bool:
        """Whether the reward is R(s) of the state alone (the paper's tasks): then the
        algorithms keep the paper's form y = R(s) + gamma max_a V(s'), bit for bit."""
        return type(self).transition_reward is System.transition_reward

    @property
    def episodic(self) -> bool:
        """Whether the task has terminal states (``terminal`` is overridden)."""
        return type(self).terminal is not System.terminal

    def derive_unobserved(self, states: np.ndarray, applied: np.ndarray) -> np.ndarray:
        """The states (n, d) with their ``"derived"`` unobserved variables filled in.

        ``states`` (n, d) holds the reported variables and the constants, NaN in the derived
        ones; ``applied`` (n,) is the command the plant applied in the step into each state
        (the JointState effort of ``actuated_joint``; NaN where unknown).  Required of a
        task that marks a variable ``"derived"``.
        """
        raise NotImplementedError(
            f"{type(self).__name__}: unobserved variables marked 'derived' need "
            f"derive_unobserved(states, applied)"
        )

    def space(self, subspace: Sequence[str] = ()) -> StateSpace:
        """The StateSpace of this system with the given common-subspace variables."""
        return StateSpace(self.state_names, self.angle_names, tuple(subspace))

    def index_of(self, names: Sequence[str]) -> np.ndarray:
        """Indices of the named state variables; ValueError for an unknown name."""
        out = []
        for n in names:
            if n not in self.state_names:
                raise ValueError(
                    f"subspace variable {n!r} is not a state of {self.kind}; "
                    f"expected one of {list(self.state_names)}"
                )
            out.append(self.state_names.index(n))
        return np.array(out, dtype=int)

    # -- dynamics -----------------------------------------------------------------
    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """dx/dt for transposed states x (d, n) (one row per variable) and actions u (n,):
        (d, n).  The continuous-time hook, integrated by ``rk4``."""
        raise NotImplementedError(
            f"{type(self).__name__} implements neither derivatives nor dynamics"
        )

    def constrain(self, x: np.ndarray) -> np.ndarray:
        """Hard limits (the cart's track) on transposed states x (d, n), after every RK4
        sub-step and after process noise; returns x (may be modified in place)."""
        return x

    def _wrap(self, s):
        return wrap_angles(s, self._angles)

    def dynamics(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """One control step of the mean model for validated states (n, d) and actions
        (n,): (n, d).  The discrete-time hook; by default RK4 of ``derivatives``."""
        return self.rk4(states, actions)

    def step(self, states: ArrayLike, actions: ArrayLike) -> np.ndarray:
        """Successor states P(s, a): the deterministic (mean) model, without process noise
        (``sample_step`` samples the noisy system).

        Parameters
        ----------
        states : (n, d) array
        actions : (n,) array or scalar, forces/torques in the system's unit.
            Any finite value is integrated; policies only emit values of ``actions``.

        Returns
        -------
        (n, d) array
        """
        s = as_batch("states", states, self.state_dim).copy()
        u = np.broadcast_to(np.asarray(actions, dtype=np.float64), (s.shape[0],))
        if not np.all(np.isfinite(u)):
            raise ValueError("actions: contains NaN/inf")
        return self.dynamics(s, u)

    def add_noise(self, successors: ArrayLike, rng: np.random.Generator | None) -> np.ndarray:
        """Mean successors P(s, a) (n, d) made samples of the real, noisy system: (n, d).

        s' = P(s, a) + e, e ~ N(0, diag(process_noise^2)) in the state's units, then
        the system's hard limits (the cart's track) and the angle wrap as in ``step``.
        One draw of shape (n, k) from ``rng`` per call, k = the number of variables with
        noise > 0; with no noise the input is returned unchanged and ``rng`` (may be
        None) is not touched.
        """
        if not self.noisy:
            return successors
        if not isinstance(rng, np.random.Generator):
            raise ValueError(
                f"rng: {self.kind} has process_noise {self.process_noise.tolist()}; a numpy "
                f"Generator is needed to sample it, got {type(rng).__name__}"
            )
        s = as_batch("successors", successors, self.state_dim).copy()
        cols = self._noisy_cols
        s[:, cols] += rng.standard_normal((s.shape[0], cols.size)) * self.process_noise[cols]
        x = self.constrain(np.ascontiguousarray(s.T))
        return self._wrap(np.ascontiguousarray(x.T))

    def sample_step(
        self, states: ArrayLike, actions: ArrayLike, rng: np.random.Generator | None
    ) -> np.ndarray:
        """A sampled successor of the real system: ``add_noise(step(states, actions), rng)``.

        (n, d) states and (n,) actions -> (n, d); equal to ``step`` without noise.
        """
        return self.add_noise(self.step(states, actions), rng)

    def rk4(self, s: ArrayLike, u: ArrayLike) -> np.ndarray:
        """Classical RK4 over ``substeps`` sub-steps of one control step: (n, d) -> (n, d)."""
        h = self.dt / self.substeps
        f = self.derivatives
        x = np.ascontiguousarray(s.T)
        for _ in range(self.substeps):
            k1 = f(x, u)
            k2 = f(x + 0.5 * h * k1, u)
            k3 = f(x + 0.5 * h * k2, u)
            k4 = f(x + h * k3, u)
            x = self.constrain(x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4))
        return self._wrap(np.ascontiguousarray(x.T))

    def successors(self, states: ArrayLike) -> np.ndarray:
        """Successors for every action: (n_actions, n, d), row a uses ``actions[a]``."""
        s = as_batch("states", states, self.state_dim)
        n = s.shape[0]
        tiled = np.tile(s, (self.n_actions, 1))
        u = np.repeat(self.actions, n)
        return self.dynamics(tiled, u).reshape(self.n_actions, n, self.state_dim)

    # -- reward and episode end -----------------------------------------------------
    def reward(self, states: ArrayLike) -> np.ndarray:
        """R(s) of states (n, d): (n,) (the paper's form; a task may instead give
        ``transition_reward``)."""
        raise NotImplementedError(
            f"{type(self).__name__} implements neither reward nor transition_reward"
        )

    def transition_reward(
        self, states: ArrayLike, actions: ArrayLike, next_states: ArrayLike
    ) -> np.ndarray:
        """r(s, a, s') of transitions (n, d), (n,), (n, d): (n,); by default R(s)."""
        return self.reward(states)

    def terminal(self, states: ArrayLike) -> np.ndarray:
        """Which states (n, d) end an episode: (n,) bool.  A terminal state is absorbing:
        no reward and no value after it.  By default none (the paper's tasks)."""
        return np.zeros(np.shape(states)[0], dtype=bool)

    def energy(self, states: ArrayLike) -> np.ndarray:
        raise NotImplementedError

    # -- sampling and description -------------------------------------------------
    def sample_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` states uniform in the box [state_low, state_high]: (n, d)."""
        n = positive_int("n", n)
        return rng.uniform(self.state_low, self.state_high, size=(n, self.state_dim))

    def sample_start_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` start states of evaluation episodes: (n, d); by default ``sample_states``
        (uniform in the box; a gymnasium task draws from its env's own ``reset()``)."""
        return self.sample_states(rng, n)

    def sample_transitions(
        self, rng: np.random.Generator, n: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n`` random transitions <s, a, s'> with a uniform over ``actions``.

        s' is sampled from the real system: with process noise the noise is drawn from
        ``rng`` after s and a (so without noise the draws are those of the mean model).
        Returns s (n, d), a (n,), s' (n, d).
        """
        s = self.sample_states(rng, n)
        a = self.actions[rng.integers(self.n_actions, size=s.shape[0])]
        return s, a, self.add_noise(self.dynamics(s.copy(), a), rng)

    def params(self) -> dict[str, Any]:
        """Every constructor argument as a plain dict: ``make_system(kind, **params())``
        rebuilds the same system (task descriptions and bags carry it)."""
        out = {}
        for name in type(self).parameter_defaults():
            v = getattr(self, name)
            out[name] = v.tolist() if isinstance(v, np.ndarray) else v
        return out

    def describe(self) -> dict[str, Any]:
        """A JSON-able task description (what the simulator node publishes latched)."""
        d = {
            "kind": self.kind,
            "state_names": list(self.state_names),
            "state_units": list(self.state_units),
            "angle_names": list(self.angle_names),
            "joints": [list(j) for j in self.joints],
            "actuated_joint": self.actuated_joint,
            "action_name": self.action_name,
            "action_unit": self.action_unit,
            "actions": self.actions.tolist(),
            "dt": self.dt,
            "substeps": self.substeps,
            "state_low": self.state_low.tolist(),
            "state_high": self.state_high.tolist(),
            "reward": self.reward_text,
            "params": self.params(),
        }
        # only where a task differs from the paper's form: the paper's descriptions (and
        # the bags that hold them) stay as they were
        if not self.state_reward:
            d["transition_reward"] = True
        if self.episodic:
            d["terminal"] = True
        if self.score_metric != System.score_metric:
            d["score_metric"] = self.score_metric
        if self.max_episode_steps is not None:
            d["max_episode_steps"] = int(self.max_episode_steps)
        if type(self).sample_start_states is not System.sample_start_states:
            d["start_states"] = "own"
        if self.unobserved:
            d["unobserved"] = [[name, how] for name, how in self.unobserved]
        return d


class LinearSystem(System):
    """A system with s' = A s + B u: stepped exactly by the zero-order-hold discretisation.

    ``expm([[A, B], [0, 0]] dt)`` gives (Ad, Bd) once; a step is then one matrix product,
    exact for a force held over the control step.  ``derivatives`` stays the reference.
    """

    def _matrices(self):
        raise NotImplementedError

    _Ad_T = _Bd = None  # by _discretise, at the first step

    def _discretise(self):
        from scipy.linalg import expm  # here: scipy.linalg is ~0.2 s of a process's start-up

        A, B = self._matrices()
        d = A.shape[0]
        M = np.zeros((d + 1, d + 1))
        M[:d, :d], M[:d, d] = A, B
        E = expm(M * self.dt)
        self._Ad_T, self._Bd = E[:d, :d].T.copy(), E[:d, d].copy()

    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        A, B = self._matrices()
        return A @ x + B[:, None] * u

    def dynamics(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        s, u = states, actions
        if self._Ad_T is None:
            # at the first step, not in __init__: a process that only checks a task (the
            # launch, a node's parameter check) never loads scipy.linalg
            self._discretise()
        # column by column rather than a BLAS product: each row's result is then
        # independent of the batch size, so a batch answered by the simulator node is
        # bit-identical to the same rows stepped in-process
        out = u[:, None] * self._Bd
        for j in range(s.shape[1]):
            out += s[:, j : j + 1] * self._Ad_T[j]
        return out


class _MassGoal:
    """Sparse goal reward shared by the two mass systems (paper, Section 6.1)."""

    def _goal_reward(self, states, goal_value, miss_value, use_velocity):
        s = as_batch("states", states, self.state_dim)
        ok = np.abs(s[:, 0] - self.goal_position) <= self.position_tolerance
        if use_velocity:
            ok &= np.abs(s[:, 1]) <= self.velocity_tolerance
        return np.where(ok, goal_value, miss_value)


class SingleMass(LinearSystem, _MassGoal):
    """m x'' = F - k x - c x' (source task of experiment 1)."""

    kind = "single_mass"
    state_names = ("x1", "v1")
    state_units = ("m", "m/s")
    joints = (("mass1", "x1", "v1"),)
    actuated_joint = "mass1"

    def __init__(
        self,
        mass: float = 1.0,
        stiffness: float = 15.0,
        damping: float = 1.0,
        goal_position: float = 1.0,
        position_tolerance: float = 0.1,
        velocity_tolerance: float = 0.2,
        goal_reward: float = 1.0,
        actions: ArrayLike = (-15.0, 0.0, 15.0),
        dt: float = 0.2,
        substeps: int = 4,
        state_low: ArrayLike = (-1.0, -3.0),
        state_high: ArrayLike = (3.0, 3.0),
        process_noise: ArrayLike = (0.0, 0.0),
    ):
        super().__init__(actions, dt, substeps, state_low, state_high, process_noise)
        self.mass = positive("mass", mass)
        self.stiffness = positive("stiffness", stiffness)
        self.damping = positive("damping", damping, allow_zero=True)
        self.goal_position = float(goal_position)
        self.position_tolerance = positive("position_tolerance", position_tolerance)
        self.velocity_tolerance = positive("velocity_tolerance", velocity_tolerance)
        self.goal_reward = positive("goal_reward", goal_reward)
        self.reward_text = (
            f"+{self.goal_reward:g} if |x1-{self.goal_position:g}| <= "
            f"{self.position_tolerance:g} m else -{self.goal_reward:g}"
        )

    def _matrices(self):
        m, k, c = self.mass, self.stiffness, self.damping
        return np.array([[0.0, 1.0], [-k / m, -c / m]]), np.array([0.0, 1.0 / m])

    def reward(self, states: ArrayLike) -> np.ndarray:
        return self._goal_reward(states, self.goal_reward, -self.goal_reward, False)

    def energy(self, states: ArrayLike) -> np.ndarray:
        s = as_batch("states", states, 2)
        return 0.5 * self.mass * s[:, 1] ** 2 + 0.5 * self.stiffness * s[:, 0] ** 2


class DoubleMass(LinearSystem, _MassGoal):
    """Two masses in a chain wall-k1-m1-k2-m2, the force acting on m1 (target of exp. 1).

    m1 x1'' = F - k1 x1 - c1 x1' + k2 (x2 - x1) + c2 (x2' - x1')
    m2 x2'' = -k2 (x2 - x1) - c2 (x2' - x1')
    """

    kind = "double_mass"
    state_names = ("x1", "v1", "x2", "v2")
    state_units = ("m", "m/s", "m", "m/s")
    joints = (("mass1", "x1", "v1"), ("mass2", "x2", "v2"))
    actuated_joint = "mass1"

    def __init__(
        self,
        mass1: float = 1.0,
        mass2: float = 1.0,
        stiffness1: float = 15.0,
        stiffness2: float = 15.0,
        damping1: float = 1.0,
        damping2: float = 1.0,
        goal_position: float = 1.0,
        position_tolerance: float = 0.1,
        velocity_tolerance: float = 0.2,
        goal_reward: float = 10.0,
        actions: ArrayLike = (-15.0, -10.0, 0.0, 10.0, 15.0),
        dt: float = 0.2,
        substeps: int = 4,
        state_low: ArrayLike = (-1.0, -3.0, -1.0, -3.0),
        state_high: ArrayLike = (3.0, 3.0, 3.0, 3.0),
        process_noise: ArrayLike = (0.0, 0.0, 0.0, 0.0),
    ):
        super().__init__(actions, dt, substeps, state_low, state_high, process_noise)
        self.mass1 = positive("mass1", mass1)
        self.mass2 = positive("mass2", mass2)
        self.stiffness1 = positive("stiffness1", stiffness1)
        self.stiffness2 = positive("stiffness2", stiffness2)
        self.damping1 = positive("damping1", damping1, allow_zero=True)
        self.damping2 = positive("damping2", damping2, allow_zero=True)
        self.goal_position = float(goal_position)
        self.position_tolerance = positive("position_tolerance", position_tolerance)
        self.velocity_tolerance = positive("velocity_tolerance", velocity_tolerance)
        self.goal_reward = positive("goal_reward", goal_reward)
        self.reward_text = (
            f"+{self.goal_reward:g} if |x1-{self.goal_position:g}| <= "
            f"{self.position_tolerance:g} m and |v1| <= "
            f"{self.velocity_tolerance:g} m/s else -{self.goal_reward:g}"
        )

    def _matrices(self):
        m1, m2 = self.mass1, self.mass2
        k1, k2, c1, c2 = self.stiffness1, self.stiffness2, self.damping1, self.damping2
        A = np.array(
            [
                [0.0, 1.0, 0.0, 0.0],
                [-(k1 + k2) / m1, -(c1 + c2) / m1, k2 / m1, c2 / m1],
                [0.0, 0.0, 0.0, 1.0],
                [k2 / m2, c2 / m2, -k2 / m2, -c2 / m2],
            ]
        )
        return A, np.array([0.0, 1.0 / m1, 0.0, 0.0])

    def reward(self, states: ArrayLike) -> np.ndarray:
        return self._goal_reward(states, self.goal_reward, -self.goal_reward, True)

    def energy(self, states: ArrayLike) -> np.ndarray:
        s = as_batch("states", states, 4)
        x1, v1, x2, v2 = s.T
        return (
            0.5 * self.mass1 * v1**2
            + 0.5 * self.mass2 * v2**2
            + 0.5 * self.stiffness1 * x1**2
            + 0.5 * self.stiffness2 * (x2 - x1) ** 2
        )


class InvertedPendulum(System):
    """m l^2 theta'' = u - b theta' + m g l sin(theta), theta = 0 upright (source of exp. 2)."""

    kind = "inverted_pendulum"
    state_names = ("theta", "omega")
    state_units = ("rad", "rad/s")
    angle_names = ("theta",)
    joints = (("pole", "theta", "omega"),)
    actuated_joint = "pole"
    action_name = "torque"
    action_unit = "N m"

    def __init__(
        self,
        mass: float = 2.25,
        length: float = 2.0 / 3.0,
        damping: float = 0.0,
        gravity: float = 9.8,
        reward_scale: float = 1.0,
        actions: ArrayLike = (-15.0, -1.0, 0.0, 1.0, 15.0),
        dt: float = 0.1,
        substeps: int = 5,
        state_low: ArrayLike = (-np.pi, -6.0),
        state_high: ArrayLike = (np.pi, 6.0),
        process_noise: ArrayLike = (0.0, 0.0),
    ):
        super().__init__(actions, dt, substeps, state_low, state_high, process_noise)
        self.mass = positive("mass", mass)
        self.length = positive("length", length)
        self.damping = positive("damping", damping, allow_zero=True)
        self.gravity = positive("gravity", gravity)
        self.reward_scale = positive("reward_scale", reward_scale)
        self.reward_text = f"{self.reward_scale:g} cos(theta)"

    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        ml2 = self.mass * self.length**2
        out = np.empty_like(x)
        out[0] = x[1]
        out[1] = (
            u - self.damping * x[1] + self.mass * self.gravity * self.length * np.sin(x[0])
        ) / ml2
        return out

    def reward(self, states: ArrayLike) -> np.ndarray:
        s = as_batch("states", states, 2)
        return self.reward_scale * np.cos(s[:, 0])

    def energy(self, states: ArrayLike) -> np.ndarray:
        s = as_batch("states", states, 2)
        return 0.5 * self.mass * self.length**2 * s[
            :, 1
        ] ** 2 + self.mass * self.gravity * self.length * np.cos(s[:, 0])


class CartPole(System):
    """Barto/gymnasium cart-pole, theta = 0 upright, cart on a track |x| <= x_limit.

    ``pole_half_length`` is l, half the pole length.  At the track ends the cart stops
    (inelastic wall): x is clipped and an outward velocity is zeroed; while the net force
    pushes it into the wall it stays there and the pole swings about a fixed pivot.
    """

    kind = "cartpole"
    state_names = ("theta", "omega", "x", "xdot")
    state_units = ("rad", "rad/s", "m", "m/s")
    angle_names = ("theta",)
    joints = (("pole", "theta", "omega"), ("cart", "x", "xdot"))
    actuated_joint = "cart"

    def __init__(
        self,
        cart_mass: float = 1.0,
        pole_mass: float = 0.1,
        pole_half_length: float = 0.5,
        gravity: float = 9.8,
        x_limit: float = 2.5,
        reward_scale: float = 10.0,
        actions: ArrayLike = (-10.0, 10.0),
        dt: float = 0.1,
        substeps: int = 5,
        state_low: ArrayLike = (-np.pi, -6.0, -2.4, -3.0),
        state_high: ArrayLike = (np.pi, 6.0, 2.4, 3.0),
        process_noise: ArrayLike = (0.0, 0.0, 0.0, 0.0),
    ):
        super().__init__(actions, dt, substeps, state_low, state_high, process_noise)
        self.cart_mass = positive("cart_mass", cart_mass)
        self.pole_mass = positive("pole_mass", pole_mass)
        self.pole_half_length = positive("pole_half_length", pole_half_length)
        self.gravity = positive("gravity", gravity)
        self.x_limit = positive("x_limit", x_limit)
        self.reward_scale = positive("reward_scale", reward_scale)
        self.reward_text = f"{self.reward_scale:g} cos(theta)"

    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        om = x[1]
        mt = self.cart_mass + self.pole_mass
        l, mp = self.pole_half_length, self.pole_mass
        sin, cos = np.sin(x[0]), np.cos(x[0])
        out = np.empty_like(x)
        out[0] = om
        out[2] = x[3]
        # in-place steps in the same order of operations as the closed form
        #   temp = (u + (mp l) w^2 sin) / mt,
        #   th'' = (g sin - cos temp) / (4/3 l - (l mp/mt) cos^2),
        #   x'' = temp - (mp l / mt) th'' cos
        # so the numbers are bit-identical, with fewer temporaries on this hot path
        temp = om * (mp * l)
        temp *= om
        temp *= sin
        temp += u
        temp /= mt
        th_acc = out[1]
        np.multiply(cos, temp, out=th_acc)
        np.subtract(self.gravity * sin, th_acc, out=th_acc)
        th_acc /= l * (4.0 / 3.0) - (l * mp / mt) * cos * cos
        np.multiply(th_acc, mp * l / mt, out=out[3])
        out[3] *= cos
        np.subtract(temp, out[3], out=out[3])
        # a cart held against a track end: the wall takes the outward force, the cart
        # stays (x'' = 0) and the pole swings about a fixed pivot, (4/3) l theta'' = g sin
        at_end = np.abs(x[2]) >= self.x_limit
        if at_end.any():  # rare: keep the common path to one comparison
            side = np.sign(x[2])
            pinned = at_end & (side * out[3] > 0) & (side * x[3] >= 0)
            out[1, pinned] = self.gravity * sin[pinned] / (l * 4.0 / 3.0)
            out[2, pinned] = 0.0
            out[3, pinned] = 0.0
        return out

    def constrain(self, x: np.ndarray) -> np.ndarray:
        lim = self.x_limit
        out = np.abs(x[2]) > lim
        if out.any():
            pos, vel = x[2, out], x[3, out]
            x[2, out] = np.clip(pos, -lim, lim)
            x[3, out] = np.where(pos * vel > 0, 0.0, vel)  # moving further out: stopped
        return x

    def reward(self, states: ArrayLike) -> np.ndarray:
        s = as_batch("states", states, 4)
        return self.reward_scale * np.cos(s[:, 0])

    def energy(self, states: ArrayLike) -> np.ndarray:
        s = as_batch("states", states, 4)
        th, om, _, xd = s.T
        mt, mp, l = self.cart_mass + self.pole_mass, self.pole_mass, self.pole_half_length
        return (
            0.5 * mt * xd**2
            + mp * l * np.cos(th) * xd * om
            + (2.0 / 3.0) * mp * l**2 * om**2
            + mp * self.gravity * l * np.cos(th)
        )


# The built-in kinds (cst_ros.core.tasks resolves every other ``system.kind``).
SYSTEMS = {cls.kind: cls for cls in (SingleMass, DoubleMass, InvertedPendulum, CartPole)}
