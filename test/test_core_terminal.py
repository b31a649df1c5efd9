"""Transition rewards and absorbing terminal states in the core, on tasks with known answers:
FVI's backups put no value after a terminal state, roll-outs stop there, evaluation reports
the episode return; a diverging FVI stops with its reason instead of an exception."""

import numpy as np
import pytest

from cst_ros.core.evaluation import evaluate_policy
from cst_ros.core.features import Features
from cst_ros.core.fitted_value_iteration import (
    FittedValueIteration,
    FittedValueIterationTransfer,
)
from cst_ros.core.policies import RandomPolicy, rollout
from cst_ros.core.systems import System
from cst_ros.core.tasks import make_system
from cst_ros.core.transfer_guard import NegativeTransferGuard


class Corridor(System):
    """x' = x + u on [0, 20], reward 1 per step; the episode ends at x >= ``end``."""

    state_names = ("x",)
    state_units = ("m",)

    def __init__(
        self,
        end: float = 10.0,
        actions=(1.0,),
        dt=1.0,
        substeps=1,
        state_low=(0.0,),
        state_high=(20.0,),
        process_noise=(0.0,),
    ):
        super().__init__(actions, dt, substeps, state_low, state_high, process_noise)
        self.end = end

    def dynamics(self, states, actions):
        return states + actions[:, None] * self.dt

    def transition_reward(self, states, actions, next_states):
        return np.ones(np.shape(states)[0])

    def terminal(self, states):
        return np.asarray(states)[:, 0] >= self.end


GAMMA = 0.9


def _values(system, fvi, states):
    return Features.for_system("quadratic", system)(states) @ fvi.psi_


def test_no_value_after_a_terminal_state():
    # every successor of [0, 5) under u = 10 is terminal: V = r = 1 exactly
    jump = Corridor(end=5.0, actions=(10.0,), state_high=(5.0,))
    S = np.linspace(0.0, 4.9, 50)[:, None]
    fvi = FittedValueIteration(gamma=GAMMA, features="quadratic", ridge=0.0).fit(jump, S)
    np.testing.assert_allclose(_values(jump, fvi, S), 1.0, atol=1e-9)
    # the same steps where the corridor never ends: V = 1 / (1 - gamma)
    endless = Corridor(end=1e9, actions=(10.0,), state_high=(5.0,))
    fvi = FittedValueIteration(
        gamma=GAMMA, features="quadratic", ridge=0.0, tol=1e-12, max_iter=2000
    ).fit(endless, S)
    np.testing.assert_allclose(_values(endless, fvi, S), 1.0 / (1.0 - GAMMA), rtol=1e-6)


def test_terminal_states_are_left_out_of_the_samples():
    c = Corridor(end=5.0, actions=(10.0,))
    S = np.array([[1.0], [2.0], [6.0], [7.0], [3.0]])
    fvi = FittedValueIteration(gamma=GAMMA, features="quadratic").fit(c, S)
    assert fvi.psi_ is not None and np.all(np.isfinite(fvi.psi_))
    with pytest.raises(ValueError, match="terminal"):
        FittedValueIteration(gamma=GAMMA, features="quadratic").fit(c, S[2:4])


def test_a_rollout_stops_at_its_first_terminal_state_and_the_return_counts_its_steps():
    c = Corridor(end=10.0)
    starts = np.array([[0.0], [6.5], [9.5]])  # 10, 4 and 1 steps to the end
    states, actions = rollout(c, RandomPolicy(c.actions, seed=0), starts, 15)
    assert np.isnan(actions[10:, 0]).all() and not np.isnan(actions[:10, 0]).any()
    assert np.isnan(actions[1:, 2]).all()
    np.testing.assert_array_equal(states[-1, :, 0], [10.0, 10.5, 10.5])  # stays there
    ev = evaluate_policy(c, RandomPolicy(c.actions, seed=0), starts, 15, gamma=GAMMA)
    np.testing.assert_array_equal(ev["returns"], [10.0, 4.0, 1.0])
    assert ev["return"] == pytest.approx(5.0)
    k = np.array([10, 4, 1])
    assert ev["discounted_return"] == pytest.approx(np.mean((1 - GAMMA**k) / (1 - GAMMA)))


class Divergent(System):
    """Tsitsiklis and Van Roy's counter-example in one feature: every state x in [1, 2] goes
    to x' = 2, reward 1; with V = psi x, least-squares backups grow by ~1.29 gamma each."""

    state_names = ("x",)

    def __init__(self, actions=(0.0,), dt=1.0, substeps=1, state_low=(1.0,), state_high=(2.0,)):
        super().__init__(actions, dt, substeps, state_low, state_high, (0.0,))

    def dynamics(self, states, actions):
        return np.full_like(states, 2.0)

    def reward(self, states):
        return np.ones(np.shape(states)[0])


class _Linear:
    n_features = 1

    def __call__(self, states):
        return np.asarray(states, dtype=float)[..., :1]


def test_a_diverging_fvi_stops_with_its_reason_not_an_exception():
    sys_ = Divergent()
    S = sys_.sample_states(np.random.default_rng(0), 200)
    fvi = FittedValueIteration(gamma=0.99, features=_Linear(), ridge=0.0, max_iter=500)
    fvi.fit(sys_, S)
    assert fvi.diverged_ and not fvi.converged_
    assert np.all(np.isfinite(fvi.psi_)) and fvi.n_iter_ < 500
    # it stopped where the next targets passed the stated bound 1e3 x (r_max / (1 - gamma)
    # + 1), not where the floats overflow (1e308): one backup (x ~1.29) from it
    bound = 1e3 * (1 / (1 - 0.99) + 1)
    assert bound / 2 < np.max(np.abs(S * fvi.psi_)) < 2 * bound
    alg4 = FittedValueIterationTransfer(
        gamma=0.99, features=_Linear(), ridge=0.0, max_outer=5, rollout_length=3
    )
    alg4.fit(sys_, RandomPolicy(sys_.actions, seed=0), 50, rng=np.random.default_rng(1))
    assert alg4.stop_reason_ == "diverged" and alg4.n_outer_ == 1
    # a contraction (gamma 0.5: factor ~0.64) converges on the same samples
    assert FittedValueIteration(gamma=0.5, features=_Linear(), ridge=0.0).fit(sys_, S).converged_


def test_the_guard_scores_a_gymnasium_task_by_its_own_rewards_and_starts():
    cartpole = make_system("gymnasium:CartPole-v1")
    always_left = RandomPolicy((0.0,), seed=0)
    random = RandomPolicy(cartpole.actions, seed=1)
    guard = NegativeTransferGuard(n_starts=20, horizon=30).fit(
        cartpole, always_left, random, np.random.default_rng(0)
    )
    # pushing one way ends the episode sooner than random pushes: fewer steps of reward 1
    assert not guard.accepted_ and guard.pi_tr_reward_ < guard.prior_reward_
    swapped = NegativeTransferGuard(n_starts=20, horizon=30).fit(
        cartpole, random, always_left, np.random.default_rng(0)
    )
    assert swapped.accepted_
