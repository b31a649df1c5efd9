"""Algorithm 4's stopping rules, sample handling and the near-optimal / speed-up metrics."""

import numpy as np
import pytest

from cst_ros.core.evaluation import Monitor, near_optimal_reference, time_to_near_optimal
from cst_ros.core.experiment import ARMS, Setup, run_seed, speedups
from cst_ros.core.fitted_value_iteration import STOP_REASONS, FittedValueIterationTransfer
from cst_ros.core.policies import RandomPolicy
from cst_ros.core.systems import System


class Line(System):
    """x in [0, 10], actions -1/+1 (clipped), reward 1 where x >= 9: the optimal policy
    is +1 everywhere (from anywhere the goal is at most 9 steps away and never left)."""

    kind = "line"
    state_names = ("x",)
    state_units = ("-",)

    def __init__(self):
        super().__init__((-1.0, 1.0), 1.0, 1, (0.0,), (10.0,))

    def dynamics(self, s, u):
        return np.clip(s + u[:, None], 0.0, 10.0)

    def reward(self, states):
        return np.where(np.asarray(states)[:, 0] >= 9.0, 1.0, 0.0)


class Bins:
    """Indicator of the unit cell of x (11 cells): can represent V* exactly."""

    n_features = 11

    def __call__(self, states):
        s = np.asarray(states)
        return (np.floor(s[..., :1]) == np.arange(11.0)).astype(float)


def _fit(**kw):
    system = Line()
    rng = np.random.default_rng(0)
    monitor = Monitor(system, system.sample_states(np.random.default_rng(1), 50), 12)
    # one backup per round: Psi is still far from its fixed point when the policy is
    # already optimal, and keeps moving (by gamma^k), so only the policy test can stop it
    fvi = FittedValueIterationTransfer(
        gamma=0.8,
        features=Bins(),
        max_iter=1,
        ridge=0.0,
        rollout_length=10,
        outer_tol=1e-12,
        max_outer=60,
        **kw,
    )
    return (
        system,
        monitor,
        fvi.fit(system, RandomPolicy(system.actions, 2), 300, rng=rng, monitor=monitor),
    )


@pytest.mark.parametrize("handling", ["replace", "accumulate"])
def test_algorithm4_stops_by_the_policy_test_at_the_known_optimum(handling):
    system, monitor, fvi = _fit(sample_handling=handling, policy_tol=0.0, patience=2)
    assert fvi.stop_reason_ == "policy" and fvi.converged_
    assert fvi.n_outer_ < 30
    states = np.linspace(0, 9.9, 100)[:, None]
    np.testing.assert_array_equal(fvi.policy_.predict(states), np.ones(100))
    # the last `patience` rounds changed no action on the monitor, and reached the goal
    assert [h["changed_share"] for h in fvi.history_[-2:]] == [0.0, 0.0]
    assert fvi.history_[-1]["monitor_reward"] == 1.0
    assert fvi.history_[0]["seconds"] <= fvi.history_[-1]["seconds"] <= fvi.fit_seconds_


def test_without_the_policy_test_the_same_run_goes_on_long_after_the_policy_settled():
    _, _, with_test = _fit(sample_handling="replace", policy_tol=0.0, patience=2)
    _, _, fvi = _fit(sample_handling="replace")
    # the Psi test never fires (Psi moves by gamma^k); the samples are compared only once
    # a round's fit has converged, many rounds later, where ties at the goal cycle
    assert fvi.stop_reason_ in ("cycle", "fixed_point", "max_outer")
    assert fvi.n_outer_ > 2 * with_test.n_outer_


def test_accumulate_keeps_every_distinct_sample():
    _, _, fvi = _fit(sample_handling="accumulate", policy_tol=0.0, patience=2)
    counts = [h["samples"] for h in fvi.history_]
    assert counts[0] == 300 and all(b >= a for a, b in zip(counts, counts[1:]))
    assert counts[-1] > 300
    assert np.unique(fvi.samples_, axis=0).shape[0] <= fvi.samples_.shape[0]
    # the grown set holds the prior's samples (distinct ones) first
    assert np.array_equal(fvi.samples_[:300], fvi.prior_samples_)


def test_bad_protocol_parameters_are_rejected():
    with pytest.raises(ValueError, match="sample_handling"):
        FittedValueIterationTransfer(sample_handling="keep")
    with pytest.raises(ValueError, match="policy_tol"):
        FittedValueIterationTransfer(policy_tol=1.5)
    with pytest.raises(ValueError, match="patience"):
        FittedValueIterationTransfer(patience=0)
    with pytest.raises(ValueError, match="monitor"):
        FittedValueIterationTransfer(policy_tol=0.1).fit(
            Line(), RandomPolicy((-1.0, 1.0)), 10, rng=np.random.default_rng(0)
        )


def test_initial_samples_replace_the_prior_roll_outs():
    system = Line()
    S0 = np.linspace(0, 10, 37)[:, None]
    fvi = FittedValueIterationTransfer(features=Bins(), rollout_length=5, max_outer=3)
    fvi.fit(system, None, 37, rng=np.random.default_rng(0), initial_samples=S0)
    np.testing.assert_array_equal(fvi.prior_samples_, S0)
    assert fvi.stop_reason_ in STOP_REASONS


def test_near_optimal_time_is_null_when_never_reached():
    assert time_to_near_optimal([1.0, 2.0, 3.0], [0.1, 0.2, 0.3], reference=10.0) == (None, None)
    assert time_to_near_optimal([1.0, 9.6, 9.0], [0.1, 0.2, 0.3], reference=10.0) == (2, 0.2)
    assert time_to_near_optimal([-3.0, -1.0], [0.1, 0.2], reference=-1.0) == (None, None)
    assert near_optimal_reference([[1.0, 4.0], [2.0, 3.5]]) == 4.0


def _row(exp, seed, arm, rounds, seconds):
    return {
        "experiment": exp,
        "samples": 7000,
        "seed": seed,
        "arm": arm,
        "alg4_rounds_to_near_optimal": rounds,
        "alg4_seconds_to_near_optimal": seconds,
    }


def test_speedups_pair_seeds_and_leave_out_runs_that_never_got_there():
    rows = [
        _row("e", 0, "transfer", 1, 1.0),
        _row("e", 0, "no_transfer", 4, 2.0),
        _row("e", 1, "transfer", 2, 1.0),
        _row("e", 1, "no_transfer", 2, 8.0),
        _row("e", 2, "transfer", 1, 1.0),
        _row("e", 2, "no_transfer", None, None),
    ]
    out = {s["metric"]: s for s in speedups(rows, baselines=("no_transfer",))}
    assert out["rounds"]["both_reached"] == 2 and out["rounds"]["reached_baseline"] == 2
    assert out["rounds"]["reached_tl"] == 3
    assert out["rounds"]["geomean"] == pytest.approx(np.sqrt(4.0 * 1.0))
    assert out["seconds"]["geomean"] == pytest.approx(np.sqrt(2.0 * 8.0))
    assert out["seconds"]["ci95_low"] < 4.0 < out["seconds"]["ci95_high"]


def test_every_arm_reports_the_near_optimal_fields():
    s = Setup.load("mass_spring")
    p = s.config.with_values(
        {"source.fvi_samples": 400, "evaluation.n_starts": 50, "fvi.max_outer": 4}
    )
    rows = run_seed(p, 3, [300])
    assert [r["arm"] for r in rows] == list(ARMS)
    ref = max(max(r["alg4_monitor_rewards"]) for r in rows)
    for r in rows:
        assert r["near_optimal_reference"] == ref
        assert r["alg4_stop_reason"] in STOP_REASONS
        assert len(r["alg4_monitor_rewards"]) == r["alg4_iterations"]
        k = r["alg4_rounds_to_near_optimal"]
        if k is None:
            assert r["alg4_seconds_to_near_optimal"] is None
            assert max(r["alg4_monitor_rewards"]) < 0.95 * ref
        else:
            assert r["alg4_monitor_rewards"][k - 1] >= 0.95 * ref
            extra = r["pi_tr_seconds"] if r["arm"] == "transfer" else 0.0
            assert r["alg4_seconds_to_near_optimal"] == pytest.approx(
                r["alg4_round_seconds"][k - 1] + extra
            )


class _RolledOutElsewhere:
    """A system that rolls its greedy re-sampling out "elsewhere" (as the graph's
    simulator does, ``RemoteSystem.rollout_greedy``): the core's delegated path, run on
    a twin of the real system; everything else is the real system's."""

    def __init__(self, system):
        self._system, self.calls = system, 0

    def __getattr__(self, name):
        return getattr(self._system, name)

    def rollout_greedy(self, policy, starts, steps, rewards=False, successors=False):
        if not successors:
            return None  # evaluations and the monitor: stepped here
        from cst_ros.core.policies import GreedyPolicy, greedy_rollout_successors

        self.calls += 1
        twin = GreedyPolicy(self._system, policy.features, policy.psi, policy.gamma)
        return greedy_rollout_successors(twin, starts, steps)


@pytest.mark.parametrize("name", ["mass_spring", "pendulum_cartpole"])
def test_re_sampling_rolled_out_elsewhere_gives_the_same_run_bit_for_bit(name):
    from cst_ros.core.experiment import random_prior, run_arm

    setup = Setup.load(name)
    n, seed = 1000, 0
    starts = setup.evaluation_starts(seed)
    here = run_arm(setup, random_prior(setup, n, seed), n, seed, starts)
    remote = _RolledOutElsewhere(setup.target)
    there = run_arm(setup, random_prior(setup, n, seed), n, seed, starts, model=remote)
    assert remote.calls == here["alg4_iterations"] - 1 > 0  # every round but the last
    timed = {k for k in here if "seconds" in k}
    assert {k: v for k, v in here.items() if k not in timed} == {
        k: v for k, v in there.items() if k not in timed
    }
