"""Core numerics: LWR, dynamics, FVI on a problem with a known optimum, features."""

import numpy as np
import pytest

from cst_ros.core.features import Features
from cst_ros.core.fitted_value_iteration import FittedValueIteration
from cst_ros.core.lwr import LocallyWeightedRegression
from cst_ros.core.systems import (
    CartPole,
    DoubleMass,
    InvertedPendulum,
    SingleMass,
    System,
)
from cst_ros.core.tasks import make_system


# -- LWR ---------------------------------------------------------------------------
def test_lwr_reproduces_a_linear_map_exactly():
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, size=(500, 3))
    W = np.array([[1.0, -2.0], [0.5, 3.0], [-1.5, 0.25]])
    Y = X @ W + np.array([0.3, -1.0])
    model = LocallyWeightedRegression(n_neighbors=12, ridge=0.0).fit(X, Y)
    Q = rng.uniform(-2, 2, size=(200, 3))
    np.testing.assert_allclose(model.predict(Q), Q @ W + np.array([0.3, -1.0]), atol=1e-9)


def test_lwr_fits_a_smooth_map_within_tolerance():
    rng = np.random.default_rng(1)
    X = rng.uniform(-np.pi, np.pi, size=(4000, 2))
    f = lambda Z: np.sin(Z[:, 0]) * np.cos(Z[:, 1])  # noqa: E731
    model = LocallyWeightedRegression(n_neighbors=16).fit(X, f(X))
    Q = rng.uniform(-2.5, 2.5, size=(500, 2))
    err = model.predict(Q) - f(Q)
    assert model.predict(Q).shape == (500,)
    assert np.sqrt(np.mean(err**2)) < 0.01  # stated tolerance: RMS 0.01
    assert np.max(np.abs(err)) < 0.05


def test_lwr_with_fewer_points_than_neighbours_and_duplicates():
    X = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    Y = np.array([1.0, 1.0, 3.0])
    out = LocallyWeightedRegression(n_neighbors=16).fit(X, Y).predict([[0.5, 0.0]])
    assert np.all(np.isfinite(out))


@pytest.mark.parametrize("ridge, bandwidth", [(1e-6, None), (0.3, None), (1e-6, 0.7)])
def test_lwr_equals_each_querys_own_weighted_least_squares(ridge, bandwidth):
    # the reference: for every query its own (k, d + 1) design [1, x - q], weighted by
    # sqrt(w), with ridge rows on the slope only, solved by lstsq, one query at a time
    rng = np.random.default_rng(4)
    X = rng.normal(size=(300, 3)) * [1.0, 10.0, 0.1]  # mixed units: standardised
    Y = np.column_stack([np.sin(X[:, 0]) + X[:, 1] / 10, X[:, 2] ** 2])
    model = LocallyWeightedRegression(n_neighbors=9, ridge=ridge, bandwidth=bandwidth).fit(X, Y)
    Q = rng.normal(size=(40, 3)) * [1.5, 10.0, 0.1]  # some outside the data
    want = np.empty((len(Q), 2))
    for j, q in enumerate(Q / model.scale_):
        dist, idx = model.tree_.query(q, k=9)
        h = dist[-1] if bandwidth is None else bandwidth
        sw = np.sqrt(np.exp(-0.5 * (dist / h) ** 2))
        design = np.column_stack([np.ones(9), model.tree_.data[idx] - q]) * sw[:, None]
        penalty = np.sqrt(ridge * sw @ sw) * np.eye(4)[1:]
        coef = np.linalg.lstsq(
            np.vstack([design, penalty]),
            np.vstack([Y[idx] * sw[:, None], np.zeros((3, 2))]),
            rcond=None,
        )[0]
        want[j] = coef[0]
    np.testing.assert_allclose(model.predict(Q), want, rtol=0, atol=1e-12)


def test_lwr_without_ridge_on_collinear_neighbours_falls_back_to_the_minimum_norm_slope():
    # every training input on the line x2 = 2 x1: the slope system is singular.  On the
    # line the prediction is exact; off it, the minimum-norm slope (along the line) gives
    # the value at the query's projection onto the line: (0.3, 0.9) -> t = 0.42
    t = np.linspace(-1.0, 1.0, 30)
    X = np.column_stack([t, 2 * t])
    model = LocallyWeightedRegression(n_neighbors=6, ridge=0.0, standardize=False)
    out = model.fit(X, 3 * t + 1).predict([[0.05, 0.1], [-0.4, -0.8], [0.3, 0.9]])
    np.testing.assert_allclose(out, [1.15, -0.2, 2.26], atol=1e-9)


# -- dynamics ------------------------------------------------------------------------
def _energy_drift(system, s0, steps):
    e0 = system.energy(s0)
    s = s0
    for _ in range(steps):
        s = system.step(s, 0.0)
    return np.max(np.abs(system.energy(s) - e0) / np.maximum(np.abs(e0), 1e-9))


@pytest.mark.parametrize(
    "system, s0",
    [
        (SingleMass(damping=0.0), [[0.5, -1.0], [2.0, 0.3]]),
        (DoubleMass(damping1=0.0, damping2=0.0), [[0.5, -1.0, 1.2, 0.0], [-0.7, 0.2, 0.1, 2.0]]),
    ],
)
def test_mass_systems_conserve_energy_without_damping_and_force(system, s0):
    assert _energy_drift(system, np.array(s0), 500) < 1e-9


def test_pendulum_conserves_energy_without_damping_and_torque():
    sysm = InvertedPendulum(damping=0.0, substeps=10)
    s0 = np.array([[3.0, 0.1], [0.2, -2.0], [-1.5, 4.0]])
    # energy is not a function of the wrapped angle alone, but cos is periodic
    assert _energy_drift(sysm, s0, 200) < 1e-5


def test_cartpole_conserves_energy_without_force():
    sysm = CartPole(substeps=10, x_limit=1e6)  # no wall contact: the energy is conserved
    s0 = np.array([[3.0, 0.5, 0.0, 0.1], [0.3, -1.0, 0.0, -0.2]])
    assert _energy_drift(sysm, s0, 200) < 1e-5


def test_exact_linear_step_matches_rk4():
    for sysm in (SingleMass(), DoubleMass()):
        rng = np.random.default_rng(2)
        s = sysm.sample_states(rng, 50)
        u = sysm.actions[rng.integers(sysm.n_actions, size=50)]
        fine = make_system(sysm.kind, substeps=200)
        np.testing.assert_allclose(sysm.step(s, u), System.rk4(fine, s.copy(), u), atol=1e-9)


def test_cart_stays_on_the_track():
    cp = CartPole()
    s = np.tile([[0.0, 0.0, 2.4, 3.0]], (1, 1))
    for _ in range(20):
        s = cp.step(s, 10.0)
        assert abs(s[0, 2]) <= cp.x_limit + 1e-12
    assert s[0, 3] <= 0.0 + 1e-9 or s[0, 2] < cp.x_limit


def test_a_cart_pushed_into_the_wall_stays_and_the_pole_pivots():
    cp = CartPole(substeps=10)
    s = np.array([[0.3, 0.0, cp.x_limit, 0.0]])
    theta = np.array([[0.3, 0.0]])
    # the fixed-pivot pole: (4/3) l theta'' = g sin(theta),
    # a pendulum with m l^2 = 4/3 l, m g l = g
    pivot = InvertedPendulum(
        mass=1.0, length=1.0, gravity=cp.gravity / (cp.pole_half_length * 4 / 3), substeps=10
    )
    for _ in range(5):
        s = cp.step(s, 10.0)
        theta = pivot.step(theta, 0.0)
        assert s[0, 2] == cp.x_limit and s[0, 3] == 0.0
    np.testing.assert_allclose(s[0, :2], theta[0], atol=1e-12)


def test_successors_match_step_for_each_action():
    cp = CartPole()
    s = cp.sample_states(np.random.default_rng(3), 7)
    succ = cp.successors(s)
    for a, u in enumerate(cp.actions):
        np.testing.assert_array_equal(succ[a], cp.step(s, u))


def test_angles_are_wrapped_and_rewards_match_the_paper():
    p = InvertedPendulum()
    s = p.step([[np.pi - 1e-3, 5.0]], 0.0)
    assert -np.pi <= s[0, 0] < np.pi
    np.testing.assert_allclose(
        CartPole().reward([[0.0, 0, 0, 0], [np.pi, 0, 0, 0]]), [10.0, -10.0]
    )
    dm = DoubleMass()
    np.testing.assert_array_equal(
        dm.reward([[1.05, 0.1, 0, 0], [1.05, 0.5, 0, 0], [1.5, 0, 0, 0]]), [10.0, -10.0, -10.0]
    )
    np.testing.assert_array_equal(SingleMass().reward([[0.95, 3.0], [0.5, 0.0]]), [1.0, -1.0])


def test_action_sets_are_the_papers():
    assert SingleMass().actions.tolist() == [-15, 0, 15]
    assert DoubleMass().actions.tolist() == [-15, -10, 0, 10, 15]
    assert InvertedPendulum().actions.tolist() == [-15, -1, 0, 1, 15]
    assert CartPole().actions.tolist() == [-10, 10]


# -- features --------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["angle3", "angle4", "squashed3", "squashed4"])
def test_polynomial_feature_columns_are_products_of_their_factors(kind):
    from cst_ros.core.features import _monomials

    cp = CartPole()
    phi = Features.for_system(kind, cp)
    s = cp.sample_states(np.random.default_rng(4), 30)
    z = phi._base(s)
    mons = _monomials(z.shape[1], int(kind[-1]), np.array([False, True, False, False, False]))
    want = np.stack([np.prod(z[:, list(m)], axis=1) for m in mons], axis=1)
    np.testing.assert_allclose(phi(s), want, rtol=0, atol=1e-15)
    assert np.all(np.abs(phi(s * 100)) <= 1.0 + 1e-12) if kind.startswith("squashed") else True


def test_quadratic_features_are_the_papers():
    phi = Features("quadratic", ("x1", "v1"))
    np.testing.assert_array_equal(phi(np.array([[2.0, 3.0]])), [[4.0, 2.0, 9.0, 3.0, 1.0]])
    assert phi.names == ["x1^2", "x1", "v1^2", "v1", "1"]
    assert Features("quadratic_cross", ("a", "b")).n_features == 6
    ang = Features("angle", ("theta", "omega"), ("theta",))
    assert ang(np.zeros((3, 5, 2))).shape == (3, 5, ang.n_features)


# -- FVI on a problem with a known optimum ---------------------------------------------
class Chain(System):
    """Five cells 0..4, actions -1/+1 (clipped), reward 1 in cell 4."""

    kind = "chain"
    state_names = ("cell",)
    state_units = ("-",)

    def __init__(self):
        super().__init__((-1.0, 1.0), 1.0, 1, (0.0,), (4.0,))

    def dynamics(self, s, u):
        return np.clip(s + u[:, None], 0.0, 4.0)

    def reward(self, states):
        return np.where(np.asarray(states)[:, 0] == 4.0, 1.0, 0.0)


class OneHot:
    n_features = 5

    def __call__(self, states):
        s = np.asarray(states)
        return (s[..., :1] == np.arange(5.0)).astype(float)


def test_fvi_reaches_the_known_optimum_on_a_chain():
    gamma = 0.8
    fvi = FittedValueIteration(gamma=gamma, features=OneHot(), tol=1e-10, max_iter=1000, ridge=0.0)
    fvi.fit(Chain(), np.arange(5.0)[:, None])
    v_star = gamma ** (4 - np.arange(5.0)) / (1 - gamma)  # walk right, then stay
    np.testing.assert_allclose(fvi.value(np.arange(5.0)[:, None]), v_star, atol=1e-8)
    assert fvi.converged_
    np.testing.assert_array_equal(fvi.policy_.predict(np.arange(4.0)[:, None]), [1, 1, 1, 1])


def test_fvi_stops_at_max_iter_and_reports_not_converged():
    fvi = FittedValueIteration(features=OneHot(), tol=1e-12, max_iter=3, ridge=0.0)
    fvi.fit(Chain(), np.arange(5.0)[:, None])
    assert fvi.n_iter_ == 3 and not fvi.converged_
