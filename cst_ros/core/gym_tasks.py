"""gymnasium environments as tasks: ``system.kind: "gymnasium:<env id>"``.

An environment whose state can be set is a ``System``: the state vector is the env's own
``unwrapped.state``, in its order; ``dynamics`` sets that state and calls the env's own
``step`` for one state at a time (the one Python loop over samples the project allows:
the env has no batched form; ``bench/bench_gym.py`` measures its cost).  What gymnasium
does not say (the names, units and angle variables of the state, a sampling box, the
JointState view) is a table entry per env, ``ENVS``; the reward r(s, a, s') and the
terminal test are the env's own, written as vectorised functions of the same floating-
point operations (test/test_gym_tasks.py checks them against ``env.step`` exactly, for
200 random states and every action of each env).

Actions: a discrete space's indices 0..n-1 are the action set; a Box space takes a grid
from the config (``actions``, in the env's unit), cast to the space's dtype (float32) as
an agent's action would be.  Evaluation follows the env's convention
(``score_metric = "return"``: the undiscounted episode return, from the env's seeded
``reset()`` distribution, over its ``max_episode_steps``).

gymnasium is an optional dependency (``pip install -e ".[gym]"``), imported only when a
gymnasium kind is built.  Only the envs of the table can be named: an env id is never
looked up in gymnasium's registry from a message (a ``module:Env`` id would import it).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._validation import as_batch, positive_int
from .systems import System

PREFIX = "gymnasium:"


@dataclass(frozen=True)
class EnvEntry:
    """What cst_ros needs to know of one env beyond gymnasium's own API."""

    state_names: tuple
    state_units: tuple
    angle_names: tuple
    joints: tuple
    actuated_joint: str
    action_name: str
    action_unit: str
    state_low: tuple
    state_high: tuple
    actions: tuple  # default action set (a discrete env: its indices)
    discrete: bool
    env_kwargs: Mapping  # the env's constructor arguments that are parameters, defaults
    dt: Callable[[Any], float]  # the env's control step [s] (1.0 where it has none)
    reward: Callable[[Any, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
    terminal: Callable[[Any, np.ndarray], np.ndarray] | None
    reward_text: str


def _cartpole_terminal(env, s):
    x, theta = s[:, 0], s[:, 2]
    return (
        (x < -env.x_threshold)
        | (x > env.x_threshold)
        | (theta < -env.theta_threshold_radians)
        | (theta > env.theta_threshold_radians)
    )


def _cartpole_reward(env, s, a, s_next):
    # from a state that has not ended: 1 (also on the step that ends it); Sutton-Barto's
    # variant 0, and -1 on the step that ends it
    if env._sutton_barto_reward:
        return np.where(_cartpole_terminal(env, s_next), -1.0, 0.0)
    return np.ones(s.shape[0])


def _pendulum_reward(env, s, a, s_next):
    # the env's own operations: u is its float32 action clipped, so u**2 and 0.001 * u**2
    # are float32 products; the sum with the float64 terms is float64
    th, thdot = s[:, 0], s[:, 1]
    u = np.clip(a.astype(np.float32), -env.max_torque, env.max_torque)
    normalized = ((th + np.pi) % (2 * np.pi)) - np.pi
    return -(normalized**2 + 0.1 * thdot**2 + 0.001 * (u**2))


def _acrobot_terminal(env, s):
    return -np.cos(s[:, 0]) - np.cos(s[:, 1] + s[:, 0]) > 1.0


def _acrobot_reward(env, s, a, s_next):
    return np.where(_acrobot_terminal(env, s_next), 0.0, -1.0)


def _mountain_car_terminal(env, s):
    return (s[:, 0] >= env.goal_position) & (s[:, 1] >= env.goal_velocity)


def _mountain_car_reward(env, s, a, s_next):
    return np.full(s.shape[0], -1.0)


def _continuous_mountain_car_reward(env, s, a, s_next):
    # 100 on reaching the goal, minus 0.1 a^2 of the float32 action (math.pow in the env)
    u = a.astype(np.float32).astype(np.float64)
    return np.where(_mountain_car_terminal(env, s_next), 100.0, 0.0) - u**2 * 0.1


_CAR_STATE = dict(
    state_names=("position", "velocity"),
    state_units=("m", "m/step"),
    angle_names=(),
    joints=(("car", "position", "velocity"),),
    actuated_joint="car",
    state_low=(-1.2, -0.07),
    state_high=(0.6, 0.07),
    env_kwargs={"goal_velocity": 0.0},
    dt=lambda env: 1.0,
    terminal=_mountain_car_terminal,
)

ENVS = {
    "CartPole-v1": EnvEntry(
        state_names=("x", "x_dot", "theta", "theta_dot"),
        state_units=("m", "m/s", "rad", "rad/s"),
        angle_names=("theta",),
        joints=(("cart", "x", "x_dot"), ("pole", "theta", "theta_dot")),
        actuated_joint="cart",
        action_name="push (0: left, 1: right)",
        action_unit="index",
        state_low=(-2.4, -2.0, -0.2, -2.0),
        state_high=(2.4, 2.0, 0.2, 2.0),
        actions=(0.0, 1.0),
        discrete=True,
        env_kwargs={"sutton_barto_reward": False},
        dt=lambda env: env.tau,
        reward=_cartpole_reward,
        terminal=_cartpole_terminal,
        reward_text="+1 per step until |theta| > 12 deg or |x| > 2.4 m ends the episode",
    ),
    "Pendulum-v1": EnvEntry(
        state_names=("theta", "theta_dot"),
        state_units=("rad", "rad/s"),
        angle_names=("theta",),
        joints=(("pole", "theta", "theta_dot"),),
        actuated_joint="pole",
        action_name="torque",
        action_unit="N m",
        state_low=(-math.pi, -8.0),
        state_high=(math.pi, 8.0),
        actions=(-2.0, 0.0, 2.0),
        discrete=False,
        env_kwargs={"g": 10.0},
        dt=lambda env: env.dt,
        reward=_pendulum_reward,
        terminal=None,
        reward_text="-(theta^2 + 0.1 theta_dot^2 + 0.001 u^2), theta normalised to [-pi, pi)",
    ),
    "Acrobot-v1": EnvEntry(
        state_names=("theta1", "theta2", "theta1_dot", "theta2_dot"),
        state_units=("rad", "rad", "rad/s", "rad/s"),
        angle_names=("theta1", "theta2"),
        joints=(("link1", "theta1", "theta1_dot"), ("link2", "theta2", "theta2_dot")),
        actuated_joint="link2",
        action_name="torque (0: -1, 1: 0, 2: +1 N m)",
        action_unit="index",
        state_low=(-math.pi, -math.pi, -4 * math.pi, -9 * math.pi),
        state_high=(math.pi, math.pi, 4 * math.pi, 9 * math.pi),
        actions=(0.0, 1.0, 2.0),
        discrete=True,
        env_kwargs={},
        dt=lambda env: env.dt,
        reward=_acrobot_reward,
        terminal=_acrobot_terminal,
        reward_text="-1 per step until the tip is 1 link above the pivot (episode ends, 0)",
    ),
    "MountainCar-v0": EnvEntry(
        **_CAR_STATE,
        action_name="push (0: left, 1: none, 2: right)",
        action_unit="index",
        actions=(0.0, 1.0, 2.0),
        discrete=True,
        reward=_mountain_car_reward,
        reward_text="-1 per step until position >= 0.5 (episode ends)",
    ),
    "MountainCarContinuous-v0": EnvEntry(
        **_CAR_STATE,
        action_name="force",
        action_unit="",
        actions=(-1.0, 0.0, 1.0),
        discrete=False,
        reward=_continuous_mountain_car_reward,
        reward_text="100 on reaching position >= 0.45 (episode ends), -0.1 u^2 per step",
    ),
}


def kinds() -> list[str]:
    """Every gymnasium kind that can be named."""
    return [PREFIX + env_id for env_id in ENVS]


def check_kind(kind: str) -> str | None:
    """Why ``kind`` is not a gymnasium kind of the table, or None (imports nothing)."""
    env_id = kind[len(PREFIX) :]
    if env_id in ENVS:
        return None
    return (
        f"{kind!r}: gymnasium env {env_id!r} has no table entry (state names, units, angles, "
        f"terminal test); supported: {kinds()}"
    )


class GymnasiumSystem(System):
    """A gymnasium env as a task (one subclass per env of ``ENVS``; see the module).

    Parameters
    ----------
    actions : the action set; a discrete env's indices (a subset of 0..n-1), a Box env's
        grid in its unit.
    state_low, state_high : the box of random states (transitions, FVI samples).
    process_noise : Gaussian std per state variable per step (default 0: the env as is).
    env_kwargs : the env's constructor arguments of the table (e.g. Pendulum-v1's ``g``).
    """

    env_id = ""
    entry: EnvEntry
    score_metric = "return"

    @classmethod
    def parameter_defaults(cls) -> dict[str, Any]:
        e = cls.entry
        return {
            "actions": list(e.actions),
            "state_low": list(e.state_low),
            "state_high": list(e.state_high),
            "process_noise": [0.0] * len(e.state_names),
            "env_kwargs": dict(e.env_kwargs),
        }

    def __init__(
        self,
        actions: Any = None,
        state_low: Any = None,
        state_high: Any = None,
        process_noise: Any = None,
        env_kwargs: Mapping | None = None,
    ):
        import gymnasium  # optional: only a gymnasium kind needs it

        defaults = self.parameter_defaults()
        kwargs = dict(defaults["env_kwargs"])
        given = {} if env_kwargs is None else dict(env_kwargs)
        unknown = sorted(set(given) - set(kwargs))
        if unknown:
            raise ValueError(
                f"env_kwargs: {self.env_id} takes {sorted(kwargs)} here, not {unknown}"
            )
        for name, value in given.items():
            if type(value) is not type(kwargs[name]):
                raise ValueError(
                    f"env_kwargs.{name}: expected {type(kwargs[name]).__name__}, got {value!r}"
                )
        kwargs.update(given)
        self.env_kwargs = kwargs
        self.env = gymnasium.make(self.env_id, **kwargs).unwrapped
        self.env.reset(seed=0)  # the env insists on a reset before a step
        space = self.env.action_space
        super().__init__(
            defaults["actions"] if actions is None else actions,
            float(self.entry.dt(self.env)),
            1,
            defaults["state_low"] if state_low is None else state_low,
            defaults["state_high"] if state_high is None else state_high,
            process_noise,
        )
        if self.entry.discrete:
            ok = np.isin(self.actions, np.arange(space.n))
            if not ok.all():
                raise ValueError(
                    f"actions: {self.env_id} has discrete actions 0..{space.n - 1}, "
                    f"got {self.actions.tolist()}"
                )
        self._action_dtype = None if self.entry.discrete else space.dtype
        self.max_episode_steps = int(gymnasium.spec(self.env_id).max_episode_steps)

    def _env_actions(self, actions):
        if self._action_dtype is None:
            if not np.all(np.isin(actions, self.actions)):
                raise ValueError(
                    f"actions: {self.env_id} takes the indices {self.actions.tolist()}, "
                    f"got {np.unique(actions)[:5].tolist()}"
                )
            return actions.astype(np.int64).tolist()
        return list(np.asarray(actions, dtype=self._action_dtype)[:, None])

    def dynamics(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The env's own ``step`` from each state (n, d) under each action (n,): (n, d)."""
        env, out = self.env, np.empty_like(states)
        fresh = hasattr(env, "steps_beyond_terminated")
        for i, a in enumerate(self._env_actions(actions)):
            env.state = states[i].copy()
            if fresh:  # every step starts a fresh episode's step (CartPole's reward)
                env.steps_beyond_terminated = None
            env.step(a)
            out[i] = env.state
        return out

    def transition_reward(
        self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray
    ) -> np.ndarray:
        """The env's reward of the transitions (n, d), (n,), (n, d): (n,)."""
        s = as_batch("states", states, self.state_dim)
        a = np.broadcast_to(np.asarray(actions, dtype=np.float64), (s.shape[0],))
        s_next = as_batch("next_states", next_states, self.state_dim)
        return self.entry.reward(self.env, s, a, s_next)

    def _terminal(self, states):
        return self.entry.terminal(self.env, as_batch("states", states, self.state_dim))

    def sample_start_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` states of the env's own ``reset()``, each seeded from ``rng``: (n, d)."""
        n = positive_int("n", n)
        out = np.empty((n, self.state_dim))
        for i, seed in enumerate(rng.integers(2**31, size=n).tolist()):
            self.env.reset(seed=seed)
            out[i] = self.env.state
        return out


_classes: dict[str, type] = {}


def system_class(kind: str) -> type[GymnasiumSystem]:
    """The ``GymnasiumSystem`` subclass of a gymnasium kind of the table."""
    problem = check_kind(kind)
    if problem:
        raise ValueError(problem)
    if kind not in _classes:
        try:
            import gymnasium  # noqa: F401 - only to say at once that it is missing
        except ImportError:
            raise ValueError(
                f"{kind!r}: gymnasium is not installed (pip install -e '.[gym]')"
            ) from None
        env_id = kind[len(PREFIX) :]
        e = ENVS[env_id]
        attrs = {
            "__module__": __name__,
            "__doc__": f"gymnasium {env_id} as a task (cst_ros.core.gym_tasks).",
            "kind": kind,
            "env_id": env_id,
            "entry": e,
            "state_names": e.state_names,
            "state_units": e.state_units,
            "angle_names": e.angle_names,
            "joints": e.joints,
            "actuated_joint": e.actuated_joint,
            "action_name": e.action_name,
            "action_unit": e.action_unit,
            "reward_text": e.reward_text,
        }
        if e.terminal is not None:
            attrs["terminal"] = GymnasiumSystem._terminal
        name = "Gym" + "".join(ch for ch in env_id if ch.isalnum())
        _classes[kind] = type(name, (GymnasiumSystem,), attrs)
    return _classes[kind]
