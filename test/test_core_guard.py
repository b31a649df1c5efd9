"""The negative-transfer guard (core/transfer_guard.py) and the guarded arm of run_seed."""

import numpy as np
import pytest

from cst_ros.core.config import ExperimentConfig
from cst_ros.core.experiment import (
    Setup,
    check_transfer,
    learn_chi,
    learn_pi_tr,
    learn_source_policy,
    run_seed,
    summarize,
)
from cst_ros.core.policies import RandomPolicy
from cst_ros.core.tasks import make_system
from cst_ros.core.transfer_guard import NegativeTransferGuard


@pytest.mark.parametrize(
    "kwargs, where",
    [
        ({"n_starts": 1}, "n_starts"),
        ({"horizon": 0}, "horizon"),
        ({"threshold": 1.5}, "threshold"),
        ({"confidence": 1.0}, "confidence"),
    ],
)
def test_bad_hyper_parameters_name_themselves(kwargs, where):
    with pytest.raises(ValueError, match=where):
        NegativeTransferGuard(**kwargs)


def test_verdict_before_fit_and_bad_rng_are_errors():
    guard = NegativeTransferGuard()
    with pytest.raises(ValueError, match="fit"):
        guard.diagnostics()
    system = make_system("single_mass")
    policy = RandomPolicy(system.actions, seed=0)
    with pytest.raises(ValueError, match="rng"):
        guard.fit(system, policy, policy, rng=0)


def test_random_against_random_is_accepted_at_about_the_stated_rate():
    # the score is a one-sided 95 % lower bound: two equal policies pass it in ~5 % of
    # the draws; 5 or more of 40 would be a miscalibrated bound (p < 0.05 by chance)
    system = make_system("double_mass")
    accepted = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        a, b = (RandomPolicy(system.actions, seed=rng.integers(2**63)) for _ in range(2))
        accepted += (
            NegativeTransferGuard(n_starts=100, horizon=20).fit(system, a, b, rng).accepted_
        )
    assert accepted <= 4


def _pi_tr(subspaces, seed, n=1000):
    config = ExperimentConfig.from_yaml("mass_spring").with_values(
        {"source.subspace": subspaces[0], "target.subspace": subspaces[1]}
    )
    setup = Setup.from_config(config)
    pi1 = learn_source_policy(setup, seed).policy_
    return setup, learn_pi_tr(setup, learn_chi(setup, n, seed), pi1, n, seed)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_paper_subspace_is_accepted_and_a_wrong_one_refused(seed):
    setup, pi_tr = _pi_tr((["x1", "v1"], ["x1", "v1"]), seed)
    right = check_transfer(setup, pi_tr, 1000, seed)
    setup, pi_tr = _pi_tr((["x1"], ["v1"]), seed)
    wrong = check_transfer(setup, pi_tr, 1000, seed)
    assert right.accepted_ and right.score_ > 0, right.describe()
    assert not wrong.accepted_ and wrong.score_ <= 0, wrong.describe()
    assert "refused" in wrong.describe() and "accepted" in right.describe()
    d = wrong.diagnostics()
    assert d["guard_accepted"] is False and d["guard_n_starts"] == 200
    assert -1.0 <= d["guard_score"] <= 1.0 and d["guard_reward_span"] == 20.0


def test_guarded_arm_is_the_chosen_arm_plus_the_guard():
    config = ExperimentConfig.from_yaml("mass_spring").with_values(
        {"fvi.max_outer": 2, "evaluation.n_starts": 100, "source.fvi_samples": 1000}
    )
    rows = run_seed(config, 0, [300], arms=("transfer", "no_transfer", "guarded"))
    by = {r["arm"]: r for r in rows}
    g = by["guarded"]
    chosen = by[g["guard_chose"]]
    assert g["guard_chose"] == ("transfer" if g["guard_accepted"] else "no_transfer")
    for key in ("alg4_final_reward", "fixed_final_reward", "alg4_iterations", "psi_alg4"):
        assert g[key] == chosen[key], key
    assert g["alg4_total_seconds"] == pytest.approx(
        g["alg4_seconds"] + g["pi_tr_seconds"] + g["guard_seconds"]
    )
    entry = next(e for e in summarize(rows) if e["arm"] == "guarded")
    assert entry["guard_accepted"] == int(g["guard_accepted"])


def test_guarded_arm_alone_runs_the_arm_it_chose():
    config = ExperimentConfig.from_yaml("mass_spring").with_values(
        {"fvi.max_outer": 2, "evaluation.n_starts": 100, "source.fvi_samples": 1000}
    )
    alone = run_seed(config, 0, [300], arms=("guarded",))
    both = run_seed(config, 0, [300], arms=("transfer", "no_transfer", "guarded"))
    assert [r["arm"] for r in alone] == ["guarded"]
    g = next(r for r in both if r["arm"] == "guarded")
    assert alone[0]["alg4_final_reward"] == g["alg4_final_reward"]
    assert alone[0]["guard_score"] == g["guard_score"]
