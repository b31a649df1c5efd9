"""Grid feature sets (issue 7, item 4): hat<k> and rbf<k>."""

import numpy as np
import pytest

from cst_ros.core.features import FEATURE_SETS, Features, is_feature_set
from cst_ros.core.fitted_value_iteration import FittedValueIteration
from cst_ros.core.systems import CartPole, DoubleMass


@pytest.mark.parametrize(
    "kind,system,p",
    [
        ("hat5", DoubleMass, 625),
        ("rbf4", CartPole, 256),
        ("hat9x7x5x5", CartPole, 1575),
        ("rbf3x3x2x2", DoubleMass, 36),
    ],
)
def test_grid_features_shape_bounded_partition_of_unity(kind, system, p):
    sys_ = system()
    phi = Features.for_system(kind, sys_)
    assert phi.n_features == p == len(phi.names)
    s = sys_.sample_states(np.random.default_rng(0), 200)
    for states in (s, 10 * s):  # inside and far outside the box
        out = phi(states)
        assert out.shape == (200, p)
        assert np.all(out >= 0) and np.all(out <= 1 + 1e-12)
        np.testing.assert_allclose(out.sum(axis=1), 1.0, atol=1e-12)
    assert phi(s.reshape(4, 50, 4)).shape == (4, 50, p)


def test_hat_features_known_values():
    phi = Features("hat3", ("x", "v"), low=(0.0, -1.0), high=(2.0, 1.0))
    # at a node: one-hot; nodes are x in {0, 1, 2}, v in {-1, 0, 1}, v varies fastest
    np.testing.assert_array_equal(phi(np.array([[1.0, 1.0]]))[0], np.eye(9)[5])
    # midway between two nodes in x: half of each
    out = phi(np.array([[0.5, -1.0]]))[0]
    np.testing.assert_allclose(out[[0, 3]], [0.5, 0.5])
    assert out.sum() == pytest.approx(1.0)
    # outside the box: clamped to the nearest face
    np.testing.assert_array_equal(phi(np.array([[7.0, -9.0]])), phi(np.array([[2.0, -1.0]])))


def test_hat_features_interpolate_multilinear_functions_exactly():
    phi = Features("hat4x3", ("x", "y"), low=(-1.0, 0.0), high=(2.0, 3.0))
    rng = np.random.default_rng(1)
    nodes = (
        np.array(np.meshgrid(np.linspace(-1, 2, 4), np.linspace(0, 3, 3), indexing="ij"))
        .reshape(2, -1)
        .T
    )
    f = lambda z: 1.0 + 2.0 * z[:, 0] - z[:, 1] + 0.5 * z[:, 0] * z[:, 1]  # noqa: E731
    s = rng.uniform((-1, 0), (2, 3), size=(50, 2))
    np.testing.assert_allclose(phi(s) @ f(nodes), f(s), atol=1e-12)


def test_angle_is_periodic():
    for kind in ("hat6", "rbf6"):
        phi = Features(kind, ("theta",), ("theta",))
        th = np.array([[-np.pi], [np.pi], [0.3], [0.3 + 2 * np.pi]])
        out = phi(th)
        np.testing.assert_allclose(out[0], out[1], atol=1e-12)
        np.testing.assert_allclose(out[2], out[3], atol=1e-12)
    # hat on the circle: node j at -pi + j * 2pi/k; midway between the last node and the first
    phi = Features("hat4", ("theta",), ("theta",))
    np.testing.assert_allclose(phi(np.array([[0.75 * np.pi]]))[0], [0.5, 0, 0, 0.5], atol=1e-12)


def test_rbf_is_symmetric_and_peaks_at_its_centre():
    phi = Features("rbf5", ("x",), low=(-1.0,), high=(1.0,))
    a, b = phi(np.array([[0.3]]))[0], phi(np.array([[-0.3]]))[0]
    np.testing.assert_allclose(a, b[::-1], atol=1e-15)
    assert np.argmax(phi(np.array([[0.5]]))[0]) == 3


@pytest.mark.parametrize("kind", ["hat1", "rbf", "hat3x3x3", "gauss5", "hat0x4", "HAT5"])
def test_invalid_grid_names_raise_naming_the_argument(kind):
    with pytest.raises(ValueError, match="features"):
        Features(kind, ("a", "b"))


def test_invalid_box_raises_naming_the_argument():
    with pytest.raises(ValueError, match="high"):
        Features("hat3", ("a",), low=(1.0,), high=(0.0,))
    with pytest.raises(ValueError, match="low"):
        Features("hat3", ("a", "b"), low=(1.0,), high=(2.0, 2.0))


def test_is_feature_set():
    assert all(is_feature_set(k) for k in FEATURE_SETS)
    assert is_feature_set("hat5") and is_feature_set("rbf9x7x5x5")
    assert not is_feature_set("hat1") and not is_feature_set("cubic")


def test_fvi_accepts_a_grid_feature_map():
    sys_ = DoubleMass()
    phi = Features.for_system("hat3", sys_)
    s = sys_.sample_states(np.random.default_rng(2), 3000)
    fvi = FittedValueIteration(features=phi, max_iter=200).fit(sys_, s)
    assert fvi.psi_.shape == (81,) and fvi.converged_
    # least squares on hat functions is not an averager: |V| may overshoot the bound
    # 10 / (1 - gamma) = 50 a little (and with ~4 samples per feature FVI diverges)
    assert np.all(np.abs(fvi.value(s)) <= 60)
