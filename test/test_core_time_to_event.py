"""Time to near-optimal as a time-to-event question, and the reference controller.

Estimators on hand-made data with known answers (none / all / some censored, ties, events
after the budget), the paired RMST ratio and its permutation p-value, the row-level
budgets, the reference controller on a task with a known optimum, and the step curves the
speed-up plot draws (their heights are fractions of runs)."""

import itertools
import math

import numpy as np
import pytest

from cst_ros.core import reference as ref
from cst_ros.core import time_to_event as tte
from cst_ros.core.config import ExperimentConfig
from cst_ros.core.systems import System

INF = math.inf


# -- Kaplan-Meier curve and RMST --------------------------------------------------------
def test_no_censoring_gives_the_fraction_of_runs_reached_and_the_mean_restricted_time():
    t, f = tte.reached_curve([1, 2, 2, 4], budget=5)
    np.testing.assert_allclose(t, [0, 1, 2, 4, 5])
    np.testing.assert_allclose(f, [0, 0.25, 0.75, 1.0, 1.0])  # a tie is one step of 2/4
    assert tte.restricted_mean([1, 2, 2, 4], 5) == pytest.approx((1 + 2 + 2 + 4) / 4)


def test_runs_that_never_get_there_count_at_the_budget():
    for never in (None, INF, float("nan")):
        t, f = tte.reached_curve([never, never, never], budget=10)
        np.testing.assert_allclose(t, [0, 10])
        np.testing.assert_allclose(f, [0, 0])
        assert tte.restricted_mean([never] * 3, 10) == pytest.approx(10.0)
    # ties and a never-reached run
    t, f = tte.reached_curve([3, 3, None, 1], budget=6)
    np.testing.assert_allclose(t, [0, 1, 3, 6])
    np.testing.assert_allclose(f, [0, 0.25, 0.75, 0.75])
    assert tte.restricted_mean([3, 3, None, 1], 6) == pytest.approx((3 + 3 + 6 + 1) / 4)
    # an event after the budget is not one within it
    np.testing.assert_allclose(tte.reached_curve([2, 8], 5)[1], [0, 0.5, 0.5])
    assert tte.restricted_mean([2, 8], 5) == pytest.approx(3.5)
    np.testing.assert_allclose(tte.restricted_times([2, 8, None], 5), [2, 5, 5])


def test_kaplan_meier_with_a_run_censored_before_the_budget():
    # runs: event at 1, event at 2, censored at 1.5, event at 3 (observed to 5)
    times, censored = [1, 2, None, 3], [5, 5, 1.5, 5]
    t, f = tte.reached_curve(times, 5, censored_at=censored)
    np.testing.assert_allclose(t, [0, 1, 2, 3, 5])
    # S: 3/4 after t=1; 2 at risk at t=2 -> 3/8; 1 at risk at t=3 -> 0
    np.testing.assert_allclose(f, [0, 0.25, 0.625, 1.0, 1.0])
    assert tte.restricted_mean(times, 5, censored_at=censored) == pytest.approx(
        1 * 1 + 0.75 * 1 + 0.375 * 1 + 0 * 2
    )


def test_rmst_is_the_mean_restricted_time_on_random_uncensored_data():
    rng = np.random.default_rng(0)
    times = np.where(rng.random(200) < 0.3, INF, rng.integers(1, 40, 200).astype(float))
    for tau in (5, 17.5, 30):
        assert tte.restricted_mean(times, tau) == pytest.approx(np.minimum(times, tau).mean())
        _, f = tte.reached_curve(times, tau)
        assert f[-1] == pytest.approx(np.mean(times <= tau))


def test_estimators_reject_bad_input():
    with pytest.raises(ValueError, match="budget"):
        tte.reached_curve([1, 2], 0)
    with pytest.raises(ValueError, match="times"):
        tte.restricted_mean([-1, 2], 5)
    with pytest.raises(ValueError, match="censored_at"):
        tte.reached_curve([1, 2], 5, censored_at=[1])


# -- paired ratio and permutation test ----------------------------------------------------
def test_sign_flip_p_values_by_hand():
    assert tte.sign_flip_p_value(np.ones(10)) == pytest.approx(1 / 1024)
    assert tte.sign_flip_p_value(np.zeros(5)) == 1.0  # ties: no evidence either way
    # d = (2, -1): sums over the 4 flips are 1, -3, 3, -1; two are >= the observed 1
    assert tte.sign_flip_p_value([2.0, -1.0]) == pytest.approx(0.5)
    assert tte.sign_flip_p_value(-np.ones(4)) == 1.0  # transfer later: p = 1
    big = tte.sign_flip_p_value(np.ones(20))  # Monte Carlo beyond 16 pairs
    assert 0 < big <= 1e-4


def test_paired_rmst_ratio_when_the_baseline_never_gets_there():
    out = tte.paired_rmst_ratio([None] * 4, [1, 2, 2, 4], budget=8)
    # per-seed ratios 8, 4, 4, 2: geometric mean 256 ** (1/4) = 4
    assert out["geomean"] == pytest.approx(4.0)
    assert out["ci95_low"] < 4.0 < out["ci95_high"]
    assert out["p_value"] == pytest.approx(1 / 16)
    assert out["rmst_baseline"] == 8.0 and out["rmst_transfer"] == pytest.approx(2.25)
    assert (out["reached_baseline"], out["reached_tl"], out["seeds"]) == (0, 4, 4)


def test_paired_rmst_ratio_ties_one_seed_and_errors():
    same = tte.paired_rmst_ratio([None, None, None], [2, 2, 2], budget=30)
    assert same["geomean"] == pytest.approx(15.0)
    assert same["ci95_low"] == pytest.approx(15.0) == same["ci95_high"]  # every seed alike
    none = tte.paired_rmst_ratio([None, None], [None, None], budget=30)
    assert none["geomean"] == 1.0 and none["p_value"] == 1.0
    one = tte.paired_rmst_ratio([3], [1], budget=5)
    assert one["geomean"] == pytest.approx(3.0) and one["ci95_low"] is None
    with pytest.raises(ValueError, match="> 0"):
        tte.paired_rmst_ratio([0, 1], [1, 1], budget=5)
    with pytest.raises(ValueError, match="shape"):
        tte.paired_rmst_ratio([1, 2], [1], budget=5)


# -- rows ---------------------------------------------------------------------------------
def _rows(curves, cap=10, references=None, stop="psi"):
    """Rows of one experiment: curves = {(arm, seed): monitor rewards per round}; every
    round takes 1 s, transfer adds 0.5 s (chi and pi_tr); R_ref = 10 for every seed."""
    rows = []
    for (arm, seed), rewards in curves.items():
        k = len(rewards)
        extra = 0.5 if arm == "transfer" else 0.0
        rows.append(
            {
                "experiment": "e",
                "samples": 7,
                "seed": seed,
                "arm": arm,
                "score_metric": "final_reward",
                "alg4_monitor_rewards": list(rewards),
                "alg4_round_seconds": [float(i + 1) for i in range(k)],
                "alg4_iterations": k,
                "alg4_seconds": float(k),
                "alg4_total_seconds": float(k) + extra,
                "pi_tr_seconds": extra,
                "alg4_stop_reason": stop,
                "alg4_rounds_to_near_optimal": None,
                "alg4_seconds_to_near_optimal": None,
            }
        )
    seeds = {s for _, s in curves}
    refs = references or {
        "e": {
            "reference_kind": "grid_vi",
            "round_cap": cap,
            "per_seed": {str(s): {"monitor": 10.0, "evaluation": 10.0} for s in seeds},
        }
    }
    return ref.add_reference(rows, refs)


CURVES = {
    ("transfer", 0): [5, 9.6, 9.7],  # near-optimal (>= 9.5) at round 2
    ("transfer", 1): [9.5],  # at round 1
    ("transfer", 2): [2, 3, 9.9, 9.9],  # at round 3
    ("no_transfer", 0): [1, 2, 3],  # never
    ("no_transfer", 1): [1, 9.8],  # at round 2
    ("no_transfer", 2): [1, 1, 1, 1, 1, 1],  # never, the longest run (6 s)
}


def test_add_reference_fills_the_times_against_0_95_r_ref():
    rows = {(r["arm"], r["seed"]): r for r in _rows(CURVES)}
    r = rows[("transfer", 0)]
    assert (r["alg4_rounds_to_reference"], r["alg4_seconds_to_reference"]) == (2, 2.5)
    assert r["reference_reward"] == 10.0 and r["reference_kind"] == "grid_vi"
    assert r["near_optimal_reference_kind"] == "best_arm" and r["alg4_max_outer"] == 10
    assert rows[("no_transfer", 0)]["alg4_rounds_to_reference"] is None
    assert rows[("no_transfer", 1)]["alg4_seconds_to_reference"] == 2.0


def test_rmst_entries_use_the_round_cap_and_the_longest_run_as_budgets():
    out = {s["metric"]: s for s in tte.rmst_speedups(_rows(CURVES), baselines=("no_transfer",))}
    r, s = out["rmst_rounds"], out["rmst_seconds"]
    assert r["budget"] == 10 and s["budget"] == 6.0 and r["exact"]
    # rounds: baseline 10, 2, 10 vs transfer 2, 1, 3 -> ratios 5, 2, 10/3
    assert r["geomean"] == pytest.approx((5 * 2 * 10 / 3) ** (1 / 3))
    # seconds: baseline 6, 2, 6 vs transfer 2.5, 1.5, 3.5
    assert s["geomean"] == pytest.approx((6 / 2.5 * 2 / 1.5 * 6 / 3.5) ** (1 / 3))
    assert r["p_value"] == pytest.approx(1 / 8) and r["near_optimal"] == "reference"
    assert (r["reached_tl"], r["reached_baseline"]) == (3, 1)
    half = {s["metric"]: s for s in tte.rmst_speedups(_rows(CURVES), budget_factor=0.5)}
    # cap 5: transfer seed 2 (round 3) still counts; the longest run within 5 rounds: 5 s
    assert half["rmst_rounds"]["budget"] == 5 and half["rmst_seconds"]["budget"] == 5.0
    assert half["rmst_rounds"]["geomean"] == pytest.approx((2.5 * 2 * 5 / 3) ** (1 / 3))
    tiny = {s["metric"]: s for s in tte.rmst_speedups(_rows(CURVES), budget_factor=0.2)}
    assert tiny["rmst_rounds"]["budget"] == 2 and tiny["rmst_rounds"]["reached_tl"] == 2
    double = tte.rmst_speedups(_rows(CURVES, stop="max_outer"), budget_factor=2.0)
    assert all(not e["exact"] and e["runs_at_cap"] == 6 for e in double)


def test_arm_time_to_event_counts_and_curves():
    entries = {e["arm"]: e for e in tte.arm_time_to_event(_rows(CURVES))}
    tl, nt = entries["transfer"], entries["no_transfer"]
    assert (tl["reached"], tl["runs"], nt["reached"]) == (3, 3, 1)
    assert tl["curve_rounds"]["t"] == [0, 1, 2, 3, 10]
    assert tl["curve_rounds"]["fraction"] == pytest.approx([0, 1 / 3, 2 / 3, 1, 1])
    assert tl["rmst_rounds"] == pytest.approx(2.0) and nt["rmst_rounds"] == pytest.approx(22 / 3)
    assert nt["curve_seconds"]["t"] == [0, 2, 6.0]


def test_the_plot_draws_the_reached_fractions_as_steps():
    pytest.importorskip("matplotlib")
    from cst_ros import speedup

    rows = _rows(CURVES)
    fig = speedup.figure(rows)
    axes = fig.axes
    assert len(axes) == 4
    for ax, metric in ((axes[2], "seconds"), (axes[3], "rounds")):
        lines = {ln.get_label().split(":")[0]: ln for ln in ax.get_lines()}
        for arm, runs in (("transfer", 3), ("no_transfer", 3)):
            y = np.asarray(lines[arm].get_ydata(), dtype=float)
            assert lines[arm].get_drawstyle() == "steps-post"
            np.testing.assert_allclose(y * runs, np.round(y * runs))  # heights k / n
            reached = sum(
                r[f"alg4_{metric}_to_reference"] is not None for r in rows if r["arm"] == arm
            )
            assert y[-1] == pytest.approx(reached / runs)
        assert lines["transfer"].get_xdata()[-1] == (6.0 if metric == "seconds" else 10)


# -- reference controller -----------------------------------------------------------------
class Line(System):
    """x in [0, 10], actions -1, 0, +1 moving x by that much; reward 1 within 0.5 of 7.
    The optimum reaches 7 in |x - 7| steps and stays: V*(x) = gamma^max(0, |x-7|) / (1 -
    gamma) for the reward of the states reached."""

    kind = "line"
    state_names = ("x",)

    def __init__(self):
        super().__init__((-1.0, 0.0, 1.0), 1.0, 1, (0.0,), (10.0,))

    def dynamics(self, states, actions):
        return np.clip(states + actions[:, None], 0.0, 10.0)

    def reward(self, states):
        return np.where(np.abs(np.asarray(states)[:, 0] - 7.0) <= 0.5, 1.0, 0.0)


def test_grid_value_iteration_finds_the_known_optimum():
    gamma = 0.8
    vi = ref.GridValueIteration(gamma, [(0.0, 10.0)], [11], tol=1e-10).fit(Line())
    g = np.arange(11.0)
    # W(g) = max_a V*(g + a) = V*(the state one step nearer the goal)
    want = gamma ** np.maximum(0, np.abs(g - 7) - 1) / (1 - gamma)
    np.testing.assert_allclose(vi.W_, want, rtol=1e-8)
    np.testing.assert_allclose(
        vi.value(Line(), g[:, None]), gamma ** np.abs(g - 7) / (1 - gamma), rtol=1e-8
    )
    controller = ref.LookaheadController(Line(), gamma, 1, leaf=vi.leaf_value)
    np.testing.assert_array_equal(controller.predict(g[:, None]), np.sign(7 - g))
    # from every start the goal is reached in |x - 7| steps and held
    s = g[:, None]
    for _ in range(10):
        s = Line().step(s, controller.predict(s))
    np.testing.assert_array_equal(s[:, 0], 7.0)


def test_lookahead_without_a_leaf_sees_as_far_as_its_depth():
    gamma, line = 0.8, Line()
    starts = np.arange(11.0)[:, None]
    deep = ref.LookaheadController(line, gamma, 7).predict(starts)
    np.testing.assert_array_equal(deep, np.sign(7 - starts[:, 0]))
    # depth 2 sees the goal only from within 2 steps; farther away every sequence ties
    # at 0 and the first action (-1) is taken
    short = ref.LookaheadController(line, gamma, 2).predict(starts)
    np.testing.assert_array_equal(short[5:10], [1, 1, 0, -1, -1])
    np.testing.assert_array_equal(short[:5], -1)


class Wavy(System):
    """A nonlinear 1-D task for checking the tree against brute force."""

    kind = "wavy"
    state_names = ("x",)

    def __init__(self):
        super().__init__((-1.0, 0.3, 1.0), 1.0, 1, (0.0,), (10.0,))

    def dynamics(self, states, actions):
        return np.clip(states + actions[:, None] * (1 + 0.1 * states), 0.0, 10.0)

    def reward(self, states):
        return np.sin(np.asarray(states)[:, 0])


def test_lookahead_matches_brute_force_over_every_action_sequence():
    sy, gamma, depth = Wavy(), 0.9, 4
    leaf = lambda s: np.cos(s[:, 0])  # noqa: E731
    starts = np.random.default_rng(1).uniform(0, 10, (25, 1))
    got = ref.LookaheadController(sy, gamma, depth, leaf=leaf).predict(starts)
    for s0, a_got in zip(starts, got):
        best, best_a = -INF, None
        for seq in itertools.product(sy.actions, repeat=depth):  # tie: the first
            s, value = s0[None, :], 0.0
            for t, a in enumerate(seq):
                s = sy.step(s, a)
                value += gamma**t * sy.reward(s)[0]
            value += gamma**depth * leaf(s)[0]
            if value > best + 1e-12:
                best, best_a = value, seq[0]
        assert a_got == best_a


def test_tensor_grid_interpolates_multilinear_functions_exactly_and_wraps_angles():
    grid = ref.TensorGrid([(0.0, 2.0), None], [5, 8])
    nodes = grid.nodes()
    f = lambda X: 3 * X[:, 0] + 1  # noqa: E731  (linear in x, constant in the angle)
    X = np.column_stack([np.linspace(-0.5, 2.5, 13), np.linspace(-4, 4, 13)])
    np.testing.assert_allclose(grid.interpolation(X) @ f(nodes), f(np.clip(X, 0, 2)))
    M = grid.interpolation(np.array([[1.0, np.pi - 1e-12], [1.0, -np.pi]]))
    np.testing.assert_allclose(M.sum(axis=1), 1.0)
    np.testing.assert_allclose(M[0].toarray(), M[1].toarray(), atol=1e-9)  # periodic


def test_reference_rewards_are_cached_as_json(tmp_path):
    cfg = ExperimentConfig.from_yaml("mass_spring").with_values(
        {"evaluation.n_starts": 30, "evaluation.monitor_starts": 20}
    )
    spec = ref.ReferenceSpec(depth=1, box=((-1.5, 3.5), (-4.5, 4.5)) * 2, counts=(9, 7, 5, 5))
    cache = ref.ReferenceCache(str(tmp_path))
    first = ref.reference_rewards(cfg, [0, 1], cache=cache, spec=spec)
    again = ref.reference_rewards(cfg, [0, 1], cache=cache, spec=spec)
    assert first["cached"] == 0 and again["cached"] == 4
    assert first["per_seed"] == again["per_seed"] and set(first["per_seed"]) == {"0", "1"}
    assert first["reference_kind"] == "grid_vi" and first["round_cap"] == 30
    assert all(p.suffix == ".json" for p in tmp_path.iterdir())
    # the grid's W is stored too: another seed needs no value iteration
    third = ref.reference_rewards(cfg, [2], cache=cache, spec=spec)
    assert third["controller"]["vi_cached"] is True
    assert ref.ReferenceCache(False).get({"a": 1}) is None
    assert ref.default_spec(Line()).kind == "lookahead"
