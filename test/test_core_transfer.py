"""Algorithms 2 and 3 on a synthetic pair with a known chi, determinism, bad input."""

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from cst_ros.core.evaluation import confidence_interval, evaluate_policy
from cst_ros.core.experiment import Setup, learn_source_policy, run_seed
from cst_ros.core.fitted_value_iteration import FittedValueIteration, FittedValueIterationTransfer
from cst_ros.core.inter_state_mapping import InterStateMapping, project_patterns
from cst_ros.core.lwr import LocallyWeightedRegression
from cst_ros.core.policies import RandomPolicy, sample_by_policy
from cst_ros.core.state_space import StateSpace
from cst_ros.core.systems import LinearSystem, SingleMass
from cst_ros.core.tasks import make_system
from cst_ros.core.transferred_policy import TransferredPolicy


class Augmented(LinearSystem):
    """The single mass (x1, v1) plus an unforced, independent oscillator (z, w)."""

    kind = "augmented"
    state_names = ("x1", "v1", "z", "w")
    state_units = ("m", "m/s", "m", "m/s")

    def __init__(self):
        super().__init__((-15.0, 0.0, 15.0), 0.2, 1, (-1, -3, -2, -2), (3, 3, 2, 2))
        self.src = SingleMass()
        self._discretise()

    def _matrices(self):
        A = np.zeros((4, 4))
        A[:2, :2], _ = self.src._matrices()
        A[2, 3], A[3, 2] = 1.0, -4.0
        return A, np.array([0.0, 1.0, 0.0, 0.0])

    def reward(self, states):
        return self.src.reward(np.asarray(states)[:, :2])


@pytest.fixture(scope="module")
def pair():
    src, tgt = SingleMass(), Augmented()
    rng = np.random.default_rng(0)
    S1, _, S1n = src.sample_transitions(rng, 20000)
    S2, _, S2n = tgt.sample_transitions(rng, 20000)
    chi = InterStateMapping(src.space(["x1", "v1"]), tgt.space(["x1", "v1"]), beta1=0.9)
    return src, tgt, chi.fit(S1, S1n, S2, S2n)


def test_algorithm2_recovers_a_known_chi(pair):
    src, tgt, chi = pair
    Q = tgt.sample_states(np.random.default_rng(1), 2000)
    err = chi.predict(Q) - Q[:, :2]  # the true chi drops (z, w)
    assert np.sqrt(np.mean(err**2)) < 0.05
    d = chi.diagnostics()
    assert 0.5 < d["matched_fraction"] <= 1.0
    assert d["matched_distance_mean"] <= chi.beta1
    assert d["n_pairs"] == 2 * d["n_matched"]  # states and successors


def test_algorithm2_rejects_all_when_beta1_is_tiny():
    src, tgt = SingleMass(), Augmented()
    rng = np.random.default_rng(2)
    S1, _, S1n = src.sample_transitions(rng, 50)
    S2, _, S2n = tgt.sample_transitions(rng, 50)
    chi = InterStateMapping(src.space(["x1", "v1"]), tgt.space(["x1", "v1"]), beta1=1e-9)
    with pytest.raises(ValueError, match="beta1"):
        chi.fit(S1, S1n, S2, S2n)


def test_all_combinations_pairs_every_source_state_with_the_matched_projection():
    # two source transitions share one projected pattern (d1 > d_c): both must be paired
    sp1 = StateSpace(("a", "b"), (), ("a",))
    sp2 = StateSpace(("a",), (), ("a",))
    S1 = np.array([[0.0, 5.0], [0.0, 7.0], [3.0, 1.0]])
    S1n = np.array([[0.1, 5.0], [0.1, 7.0], [3.0, 1.0]])
    S2, S2n = np.array([[0.0]]), np.array([[0.1]])
    chi = InterStateMapping(sp1, sp2, beta1=0.5, use_successors=False, n_neighbors=1).fit(
        S1, S1n, S2, S2n
    )
    assert chi.n_pairs_ == 2
    assert sorted(chi.chi_.Y_[:, 1].tolist()) == [5.0, 7.0]


def test_kdtree_matching_equals_brute_force():
    rng = np.random.default_rng(3)
    sp = StateSpace(("x", "v"), (), ("x", "v"))
    S1, S1n, S2, S2n = (rng.normal(size=(400, 2)) for _ in range(4))
    chi = InterStateMapping(sp, sp, beta1=0.9).fit(S1, S1n, S2, S2n)
    D = cdist(project_patterns(sp, S2, S2n), project_patterns(sp, S1, S1n))
    np.testing.assert_array_equal(chi.match_index_, D.argmin(axis=1))
    np.testing.assert_allclose(chi.distances_, D.min(axis=1))


def test_angles_are_matched_across_the_seam():
    sp = StateSpace(("theta",), ("theta",), ("theta",))
    P = project_patterns(sp, np.array([[np.pi - 0.01]]), np.array([[np.pi - 0.01]]))
    Q = project_patterns(sp, np.array([[-np.pi + 0.01]]), np.array([[-np.pi + 0.01]]))
    assert np.linalg.norm(P - Q) < 0.03


def test_algorithm3_transfers_the_source_policy(pair):
    src, tgt, chi = pair
    fvi = FittedValueIterationTransfer(features="quadratic_cross", max_outer=10)
    pi1 = fvi.fit(src, RandomPolicy(src.actions, 0), 3000, rng=np.random.default_rng(4)).policy_
    states = tgt.sample_states(np.random.default_rng(5), 3000)
    pi_tr = TransferredPolicy(beta2=1.5).fit(chi, pi1, src, tgt, states)
    assert pi_tr.accepted_fraction_ > 0.9
    Q = tgt.sample_states(np.random.default_rng(6), 1000)
    agree = np.mean(pi_tr.predict(Q) == pi1.predict(Q[:, :2]))
    assert agree > 0.85
    assert set(np.unique(pi_tr.predict(Q))) <= set(tgt.actions)


def test_pi_tr_snaps_to_the_nearest_valid_action():
    pi = TransferredPolicy(n_neighbors=1).fit_pairs(
        [[0.0], [1.0], [2.0]], [-15.0, 0.0, 15.0], [-15.0, -10.0, 0.0, 10.0, 15.0]
    )
    np.testing.assert_array_equal(pi.predict([[0.0], [1.0], [2.0]]), [-15.0, 0.0, 15.0])
    pi.lwr_.Y_[:] = np.array([[-12.0], [4.0], [11.0]])
    np.testing.assert_array_equal(pi.predict([[0.0], [1.0], [2.0]]), [-10.0, 0.0, 10.0])


# -- determinism ------------------------------------------------------------------------
def _small_params():
    s = Setup.load("mass_spring")
    return s.config.with_values(
        {"source.fvi_samples": 400, "evaluation.n_starts": 50, "fvi.max_outer": 3}
    )


def test_same_seed_gives_the_same_result():
    a = run_seed(_small_params(), 7, [300])
    b = run_seed(_small_params(), 7, [300])
    for ra, rb in zip(a, b):
        for k in (
            "psi_fixed",
            "psi_alg4",
            "fixed_final_reward",
            "pi_tr_final_reward",
            "chi_matched_fraction",
            "alg4_iterations",
        ):
            assert ra[k] == rb[k], k
    c = run_seed(_small_params(), 8, [300])
    assert c[0]["psi_fixed"] != a[0]["psi_fixed"]


def test_both_experiments_load_and_run_a_tiny_seed():
    for name in ("mass_spring", "pendulum_cartpole"):
        s = Setup.load(name)
        s = Setup.from_config(
            s.config.with_values({"source.fvi_samples": 200, "fvi.max_outer": 2})
        )
        src = learn_source_policy(s, 0)
        assert np.all(np.isfinite(src.psi_))


# -- bad input ------------------------------------------------------------------------
BAD_STATES = [
    ("wrong shape", np.zeros((5, 3))),
    ("NaN", np.full((5, 2), np.nan)),
    ("inf", np.full((5, 2), np.inf)),
    ("empty", np.zeros((0, 2))),
    ("3-D", np.zeros((2, 2, 2))),
]


@pytest.mark.parametrize("label, bad", BAD_STATES, ids=[b[0] for b in BAD_STATES])
def test_public_functions_reject_bad_states(label, bad, pair):
    src, tgt, chi = pair
    good = src.sample_states(np.random.default_rng(0), 5)
    calls = [
        ("states", lambda: src.step(bad, 0.0)),
        ("states", lambda: src.successors(bad)),
        ("states", lambda: src.reward(bad)),
        ("states", lambda: FittedValueIteration().fit(src, bad)),
        ("starts", lambda: evaluate_policy(src, RandomPolicy(src.actions), bad, 10)),
        (
            "S1",
            lambda: InterStateMapping(src.space(["x1", "v1"]), tgt.space(["x1", "v1"])).fit(
                bad, good, good, good
            ),
        ),
        ("starts", lambda: sample_by_policy(src, RandomPolicy(src.actions), 10, 5, starts=bad)),
    ]
    if label != "wrong shape":  # LWR takes any input dimension
        calls.append(("X", lambda: LocallyWeightedRegression().fit(bad, np.zeros(len(bad)))))
    for name, call in calls:
        with pytest.raises(ValueError, match=name):
            call()


def test_predict_rejects_bad_queries(pair):
    src, tgt, chi = pair
    with pytest.raises(ValueError, match="S2"):
        chi.predict(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        chi.predict(np.full((1, 4), np.nan))
    with pytest.raises(ValueError, match="not fitted"):
        TransferredPolicy().predict(np.zeros((1, 4)))
    with pytest.raises(ValueError, match="not fitted"):
        LocallyWeightedRegression().predict(np.zeros((1, 4)))
    assert chi.predict(np.zeros((0, 4))).shape == (0, 2)


@pytest.mark.parametrize(
    "make, name",
    [
        (lambda: TransferredPolicy(beta2=0.0), "beta2"),
        (lambda: TransferredPolicy(beta2=-1.0), "beta2"),
        (
            lambda: InterStateMapping(
                StateSpace(("x",), (), ("x",)), StateSpace(("x",), (), ("x",)), beta1=0
            ),
            "beta1",
        ),
        (
            lambda: InterStateMapping(
                StateSpace(("x",), (), ("x",)), StateSpace(("x",), (), ("x",)), beta1=float("nan")
            ),
            "beta1",
        ),
        (lambda: SingleMass().space(["x1", "speed"]), "speed"),
        (lambda: StateSpace(("x",), (), ("y",)), "'y'"),
        (lambda: FittedValueIteration(gamma=1.0), "gamma"),
        (lambda: FittedValueIteration(features="cubic"), "features"),
        (lambda: FittedValueIteration(max_iter=0), "max_iter"),
        (lambda: LocallyWeightedRegression(n_neighbors=0), "n_neighbors"),
        (lambda: make_system("triple_mass"), "kind"),
        (lambda: make_system("single_mass", mass=-1.0), "mass"),
        (lambda: make_system("single_mass", colour=1), "single_mass"),
        (lambda: make_system("cartpole", dt=float("inf")), "dt"),
        (lambda: confidence_interval([]), "values"),
    ],
)
def test_bad_parameters_raise_value_errors_naming_them(make, name):
    with pytest.raises(ValueError, match=name):
        make()
