"""Process noise of the systems and the learned dynamics model (core/dynamics_model.py)."""

import numpy as np
import pytest

from cst_ros.core.config import ExperimentConfig, system_defaults
from cst_ros.core.dynamics_model import LearnedDynamics, LearnedSystem
from cst_ros.core.evaluation import Monitor, evaluate_policy
from cst_ros.core.fitted_value_iteration import (
    FittedValueIteration,
    FittedValueIterationTransfer,
)
from cst_ros.core.policies import RandomPolicy, rollout
from cst_ros.core.systems import SYSTEMS
from cst_ros.core.tasks import make_system


def rng(seed=0):
    return np.random.default_rng(seed)


# -- process noise -------------------------------------------------------------------
@pytest.mark.parametrize("kind", sorted(SYSTEMS))
def test_noise_zero_is_the_deterministic_model_bit_for_bit(kind):
    sy, zero = (
        make_system(kind),
        make_system(kind, process_noise=system_defaults(kind)["process_noise"]),
    )
    assert not sy.noisy and sy.process_noise.tolist() == [0.0] * sy.state_dim
    g1, g2 = rng(3), rng(3)
    S, A, Sn = sy.sample_transitions(g1, 500)
    # the pre-noise recipe: states, actions, then the mean model, and nothing else drawn
    S2 = g2.uniform(sy.state_low, sy.state_high, size=(500, sy.state_dim))
    A2 = sy.actions[g2.integers(sy.n_actions, size=500)]
    np.testing.assert_array_equal(S, S2)
    np.testing.assert_array_equal(A, A2)
    np.testing.assert_array_equal(Sn, sy.step(S, A))
    assert g1.random() == g2.random()  # the stream is left where it was
    np.testing.assert_array_equal(zero.sample_step(S, A, None), sy.step(S, A))
    assert sy.add_noise(Sn, None) is Sn


def test_noise_has_the_stated_std_per_variable():
    sigma = (0.05, 0.2, 0.0, 0.1)
    sy = make_system("double_mass", process_noise=sigma)
    base = make_system("double_mass")
    S = base.sample_states(rng(1), 20000)
    A = base.actions[rng(2).integers(base.n_actions, size=20000)]
    e = sy.sample_step(S, A, rng(4)) - base.step(S, A)
    std = e.std(axis=0, ddof=1)
    # the std of a sample std of 20000 normals is sigma / sqrt(2 * 20000) = 0.5 %: 3 %
    np.testing.assert_allclose(std[[0, 1, 3]], np.array(sigma)[[0, 1, 3]], rtol=0.03)
    assert std[2] == 0.0
    np.testing.assert_allclose(e.mean(axis=0), 0.0, atol=0.01)
    # sample_transitions draws the noise after s and a: same s and a, different s'
    S1, A1, N1 = sy.sample_transitions(rng(5), 100)
    S0, A0, N0 = base.sample_transitions(rng(5), 100)
    np.testing.assert_array_equal(S1, S0)
    np.testing.assert_array_equal(A1, A0)
    assert not np.allclose(N1, N0)


def test_noisy_angles_wrapped_and_cart_kept_on_the_track():
    sy = make_system("cartpole", process_noise=(3.0, 0.1, 5.0, 0.1))
    S = np.tile([np.pi - 0.01, 0.0, 2.4, 1.0], (2000, 1))
    out = sy.sample_step(S, np.full(2000, 10.0), rng(0))
    assert np.all(out[:, 0] >= -np.pi) and np.all(out[:, 0] < np.pi)
    assert np.all(np.abs(out[:, 2]) <= sy.x_limit)


@pytest.mark.parametrize(
    "value, match",
    [
        ((0.1,), "process_noise: expected length 2"),
        ((0.1, -0.1), "process_noise: every entry must be >= 0"),
        ((0.1, float("nan")), "process_noise: contains NaN"),
        ("abc", "process_noise"),
    ],
)
def test_bad_process_noise_rejected(value, match):
    with pytest.raises(ValueError, match=match):
        make_system("single_mass", process_noise=value)


def test_process_noise_is_a_config_parameter():
    assert system_defaults("cartpole")["process_noise"] == (0.0, 0.0, 0.0, 0.0)
    c = ExperimentConfig.from_yaml("mass_spring")
    d = {"target": {"system": {**c.target.system, "process_noise": [0.1, 0.0, 0.0, 0.0]}}}
    c2 = ExperimentConfig.from_dict(d)
    assert make_system(**c2.target.system).noisy
    d["target"]["system"]["process_noise"] = [0, 0, 0, 0]
    with pytest.raises(ValueError, match="process_noise"):
        ExperimentConfig.from_dict(d)


def test_noisy_rollouts_need_an_rng_and_monitor_replays_its_noise():
    sy = make_system("single_mass", process_noise=(0.05, 0.1))
    pol = RandomPolicy(sy.actions, seed=0)
    with pytest.raises(ValueError, match="rng"):
        rollout(sy, pol, sy.sample_states(rng(), 3), 4)
    with pytest.raises(ValueError, match="rng"):
        evaluate_policy(sy, pol, sy.sample_states(rng(), 3), 4)
    const = RandomPolicy([15.0])
    m = Monitor(sy, sy.sample_states(rng(), 50), 10, rng=rng(7))
    assert m(const)[0] == m(const)[0]
    a = evaluate_policy(sy, const, m.states, 10, rng=rng(8))["final_rewards"]
    b = evaluate_policy(make_system("single_mass"), const, m.states, 10)["final_rewards"]
    assert not np.array_equal(a, b)


def test_alg4_on_a_noisy_system_is_reproducible_and_needs_noise_rng():
    sy = make_system("single_mass", process_noise=(0.02, 0.05))
    kw = dict(features="quadratic", max_outer=3, rollout_length=10, max_iter=50)
    starts = sy.sample_states(rng(1), 20)
    with pytest.raises(ValueError, match="noise_rng"):
        FittedValueIterationTransfer(**kw).fit(sy, RandomPolicy(sy.actions), 200, starts=starts)
    runs = [
        FittedValueIterationTransfer(**kw).fit(
            sy, RandomPolicy(sy.actions, seed=2), 200, starts=starts, noise_rng=rng(3)
        )
        for _ in range(2)
    ]
    np.testing.assert_array_equal(runs[0].psi_, runs[1].psi_)
    # the prior's visited states are noisy samples, not mean-model successors
    S = runs[0].prior_samples_.reshape(20, 10, 2)
    succ = make_system("single_mass").successors(S[:, :-1].reshape(-1, 2))  # (A, 180, 2)
    gap = np.min(np.abs(succ - S[:, 1:].reshape(-1, 2)).max(axis=2), axis=0)
    assert np.all(gap > 0) and np.median(gap) > 0.01


# -- learned dynamics ----------------------------------------------------------------
def test_learned_dynamics_recovers_a_linear_system():
    sy = make_system("double_mass")
    S, A, Sn = sy.sample_transitions(rng(0), 3000)
    model = LearnedDynamics.for_system(sy).fit(S, A, Sn)
    St, At, Snt = sy.sample_transitions(rng(1), 1000)
    err = model.one_step_error(St, At, Snt)
    assert err.shape == (4,)
    box = sy.state_high - sy.state_low
    assert np.all(err < 1e-4 * box), err
    np.testing.assert_allclose(model.successors(St[:5])[2], sy.successors(St[:5])[2], atol=1e-3)
    d = model.diagnostics()
    assert d["n_transitions"] == 3000 and sum(d["transitions_per_action"]) == 3000
    assert set(d["one_step_rmse"]) == {"x1", "v1", "x2", "v2"}


def test_learned_dynamics_handles_the_angle_seam():
    sy = make_system("inverted_pendulum")
    S, A, Sn = sy.sample_transitions(rng(0), 4000)
    model = LearnedDynamics.for_system(sy).fit(S, A, Sn)
    # states just either side of +-pi, moving across the seam
    th = np.array([np.pi - 0.02, -np.pi + 0.02, np.pi - 0.05, -np.pi + 0.05])
    om = np.array([1.5, -1.5, 0.8, -0.8])
    Sq = np.stack([th, om], axis=1)
    Aq = np.zeros(4)
    pred, true = model.predict(Sq, Aq), sy.step(Sq, Aq)
    assert np.all(pred[:, 0] >= -np.pi) and np.all(pred[:, 0] < np.pi)
    dth = (pred[:, 0] - true[:, 0] + np.pi) % (2 * np.pi) - np.pi
    assert np.max(np.abs(dth)) < 1e-2 and np.max(np.abs(pred[:, 1] - true[:, 1])) < 5e-2
    # the successors did cross the seam (a naive difference would be ~2 pi off)
    assert np.any(np.sign(true[:, 0]) != np.sign(th))


def test_learned_system_runs_algorithm_1_end_to_end():
    sy = make_system("single_mass")
    S, A, Sn = sy.sample_transitions(rng(0), 2000)
    learned = LearnedSystem(sy, LearnedDynamics.for_system(sy).fit(S, A, Sn))
    assert learned.kind == sy.kind and learned.state_names == sy.state_names
    assert not learned.noisy
    states = sy.sample_states(rng(1), 500)
    kw = dict(features="quadratic", max_iter=100)
    on_model = FittedValueIteration(**kw).fit(learned, states)
    on_true = FittedValueIteration(**kw).fit(sy, states)
    np.testing.assert_allclose(on_model.psi_, on_true.psi_, rtol=1e-3, atol=1e-3)
    starts = sy.sample_states(rng(2), 100)
    # a greedy policy planning on the model, evaluated on the true system
    r_model = evaluate_policy(sy, on_model.policy_, starts, 30)["final_reward"]
    r_true = evaluate_policy(sy, on_true.policy_, starts, 30)["final_reward"]
    assert abs(r_model - r_true) <= 0.05
    assert learned.describe()["dynamics"] == "learned"


def test_rollout_with_a_model_policy_steps_the_true_system():
    sy = make_system("single_mass")
    S, A, Sn = sy.sample_transitions(rng(0), 300)
    model = LearnedDynamics.for_system(sy, n_neighbors=1).fit(S, A, Sn)  # a crude model
    learned = LearnedSystem(sy, model)
    fvi = FittedValueIteration(features="quadratic", max_iter=20).fit(learned, S)
    states, actions = rollout(sy, fvi.policy_, S[:10], 5)
    np.testing.assert_array_equal(
        states[1:], np.stack([sy.step(states[t], actions[t]) for t in range(5)])
    )


@pytest.mark.parametrize(
    "S, A, Sn, match",
    [
        (np.full((10, 2), np.nan), np.zeros(10), np.zeros((10, 2)), "S: contains"),
        (np.zeros((10, 3)), np.zeros(10), np.zeros((10, 2)), "S: expected 2 columns"),
        (np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), "S: empty"),
        (np.zeros((10, 2)), np.zeros(9), np.zeros((10, 2)), r"A: expected shape \(10,\)"),
        (np.zeros((10, 2)), np.full(10, 7.0), np.zeros((10, 2)), "A: 10 action.* not in"),
        (np.zeros((10, 2)), np.zeros(10), np.zeros((9, 2)), "S_next: expected 10 rows"),
        (np.zeros((10, 2)), np.zeros(10), np.zeros((10, 2)), r"no transitions for action"),
    ],
)
def test_learned_dynamics_validation(S, A, Sn, match):
    with pytest.raises(ValueError, match=match):
        LearnedDynamics.for_system(make_system("single_mass")).fit(S, A, Sn)


def test_learned_dynamics_predict_validation():
    sy = make_system("single_mass")
    model = LearnedDynamics.for_system(sy)
    with pytest.raises(ValueError, match="not fitted"):
        model.predict(np.zeros((1, 2)), [0.0])
    model.fit(*sy.sample_transitions(rng(0), 300))
    with pytest.raises(ValueError, match="not in the action set"):
        model.predict(np.zeros((2, 2)), [0.0, 1.0])
    assert model.predict(np.zeros((0, 2)), np.zeros(0)).shape == (0, 2)
    with pytest.raises(ValueError, match="model: its states"):
        LearnedSystem(make_system("double_mass"), model)
