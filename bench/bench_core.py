"""Core-library benchmarks; every ratio is against a baseline measured in this run.

    python bench/bench_core.py [--quick]

1. Algorithm 2 matching: KD-tree vs naive all-pairs distances, 10^4 x 10^4 (same result).
2. chi from 10^5 x 10^5 transitions (target <= 5 s).
3. LWR batched predict vs one query at a time.
4. The full Table 1 grid: 2 experiments x 3 sample counts x 4 arms (transfer, no_transfer,
   uniform; guarded = the guard + a copy of one of the first two) x 10 seeds plus the
   source policies (target <= 60 s on 2 cores, goal 30 s), with the per-stage shares.
5. The grid's numpy floor: one greedy roll-out from the evaluation's 1000 starts against
   the same roll-out from 0.2x (the monitor's 200 states), 2x and 7x the starts in one
   batch (what numpy's per-call overhead and the caches cost at the grid's batch sizes),
   the share of libm's sin and cos in the cart-pole's dynamics, and the grid with every
   stage at its best batch's cost per start: a lower bound with the same arithmetic.
"""

import argparse
import os
import sys
import time

import numpy as np
from scipy.spatial.distance import cdist

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from cst_ros.core.config import EXPERIMENTS  # noqa: E402
from cst_ros.core.experiment import Setup, run_grid  # noqa: E402
from cst_ros.core.features import Features  # noqa: E402
from cst_ros.core.inter_state_mapping import InterStateMapping, project_patterns  # noqa: E402
from cst_ros.core.lwr import LocallyWeightedRegression  # noqa: E402
from cst_ros.core.policies import GreedyPolicy, rollout  # noqa: E402
from cst_ros.core.systems import CartPole, DoubleMass, SingleMass  # noqa: E402


def timed(fn, *a, **k):
    t = time.perf_counter()
    out = fn(*a, **k)
    return out, time.perf_counter() - t


def transitions(n, seed=0):
    rng = np.random.default_rng(seed)
    src, tgt = SingleMass(), DoubleMass()
    S1, _, S1n = src.sample_transitions(rng, n)
    S2, _, S2n = tgt.sample_transitions(rng, n)
    return src, tgt, S1, S1n, S2, S2n


def naive_match(P1, P2, chunk=1000):
    """All-pairs reference: the n2 x n1 distances, block by block."""
    idx, dist = np.empty(len(P2), int), np.empty(len(P2))
    for i in range(0, len(P2), chunk):
        D = cdist(P2[i : i + chunk], P1)
        idx[i : i + chunk] = D.argmin(axis=1)
        dist[i : i + chunk] = D[np.arange(len(D)), idx[i : i + chunk]]
    return idx, dist


def bench_matching(n):
    src, tgt, S1, S1n, S2, S2n = transitions(n)
    sp1, sp2 = src.space(["x1", "v1"]), tgt.space(["x1", "v1"])
    chi, t_kd = timed(InterStateMapping(sp1, sp2).fit, S1, S1n, S2, S2n)
    (idx, dist), t_naive = timed(
        naive_match, project_patterns(sp1, S1, S1n), project_patterns(sp2, S2, S2n)
    )
    same = np.array_equal(idx, chi.match_index_) and np.allclose(dist, chi.distances_)
    print(
        f"[matching {n}x{n}] KD-tree chi.fit {t_kd:.3f} s (incl. LWR build), naive all-pairs "
        f"match only {t_naive:.3f} s, ratio naive/kd = {t_naive / t_kd:.1f}x, same result: {same}"
    )
    return same


def bench_chi(n):
    src, tgt, S1, S1n, S2, S2n = transitions(n, seed=1)
    chi, t = timed(
        InterStateMapping(src.space(["x1", "v1"]), tgt.space(["x1", "v1"])).fit, S1, S1n, S2, S2n
    )
    _, tp = timed(chi.predict, S2[:10000])
    print(
        f"[chi {n}x{n}] fit {t:.3f} s (target <= 5 s: {'ok' if t <= 5 else 'MISSED'}, "
        f"{5 / t:.1f}x margin), matched {chi.matched_fraction_:.3f}; "
        f"predict 10^4 states {tp:.3f} s"
    )
    return t <= 5


def bench_lwr():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(20000, 4))
    m = LocallyWeightedRegression().fit(X, X @ [1.0, 2.0, 3.0, 4.0])
    Q = rng.normal(size=(500, 4))
    batched, tb = timed(m.predict, Q)
    loop, tl = timed(lambda: np.concatenate([m.predict(q[None]) for q in Q]))
    print(
        f"[LWR 500 queries] batched {tb * 1e3:.1f} ms, one at a time {tl * 1e3:.1f} ms, "
        f"ratio {tl / tb:.1f}x, same: {np.allclose(batched, loop)}"
    )


STAGES = (
    ("source policy (Alg. 4) + its evaluation", "source_seconds"),
    ("chi + pi_tr (Alg. 2, 3)", "pi_tr_seconds"),
    ("target Alg. 4: prior sampling", "alg4_prior_seconds"),
    ("target Alg. 4: rounds", "alg4_rounds_seconds"),
    ("target Alg. 4: monitor roll-outs", "alg4_monitor_seconds"),
    ("target Alg. 1 on the prior's samples", "fixed_seconds"),
    ("evaluations (A1 and A4, 1000 starts)", "evaluation_seconds"),
    ("negative-transfer guard (guarded arm)", "guard_seconds"),
)


def stage_shares(rows):
    """CPU seconds per stage summed over the grid's rows; per-seed and per-count stages
    are counted once (they are copied into every row of their seed / count)."""
    totals = dict.fromkeys((k for _, k in STAGES), 0.0)
    seen_seed, seen_count = set(), set()
    for r in rows:
        if (r["experiment"], r["seed"]) not in seen_seed:
            seen_seed.add((r["experiment"], r["seed"]))
            totals["source_seconds"] += r["source_seconds"]
        if (r["experiment"], r["seed"], r["samples"]) not in seen_count:
            seen_count.add((r["experiment"], r["seed"], r["samples"]))
            totals["pi_tr_seconds"] += r["pi_tr_seconds"]
        if r["arm"] == "guarded":  # its Algorithm 4 is a copy of another arm's run
            totals["guard_seconds"] += r["guard_seconds"]
            continue
        for k in (
            "alg4_prior_seconds",
            "alg4_monitor_seconds",
            "fixed_seconds",
            "evaluation_seconds",
        ):
            totals[k] += r[k]
        totals["alg4_rounds_seconds"] += r["alg4_seconds"] - r["alg4_prior_seconds"]
    return totals


def bench_grid(seeds):
    t0 = time.perf_counter()
    rows = run_grid(list(EXPERIMENTS), range(seeds), [1000, 5000, 10000])
    wall = time.perf_counter() - t0
    print(
        f"[grid] {len(rows)} rows ({seeds} seeds x 2 experiments x 3 counts x 4 arms, the "
        f"guarded one a copy of another plus its guard; {2 * seeds} source policies) on "
        f"{os.cpu_count()} cores: {wall:.1f} s "
        f"(target <= 60 s: {'ok' if wall <= 60 else 'MISSED'}, goal 30 s; ratio "
        f"{60 / wall:.2f}x); the paper reports ~6 h for one seed: {6 * 3600 * seeds / wall:.0f}x"
    )
    totals = stage_shares(rows)
    cpu = sum(totals.values())
    for label, k in STAGES:
        print(f"  {label:<40} {totals[k]:7.1f} s  {100 * totals[k] / cpu:5.1f} %")
    print(f"  {'(sum of the stages, CPU seconds)':<40} {cpu:7.1f} s")
    return wall, totals


def bench_rollout_floor(grid_wall=None, shares=None, repeats=5):
    """Seconds per 1000 starts of one greedy roll-out from the evaluation's starts at
    0.2x (the monitor's 200 states), 1x (an evaluation), 2x and 7x the starts in one
    batch, alternated in this process (so that the VM's speed hits all alike), best of
    ``repeats``.  psi is random: a roll-out of these tasks costs the same for any psi (no
    terminal states: every start is stepped every step).  With the grid's wall seconds
    and stage shares it prints a lower bound of the grid: every stage at the best batch
    size's cost per start (the monitor from its own 200 states)."""
    factors = (0.2, 1, 2, 7)
    gains = {}
    for name in EXPERIMENTS:
        setup = Setup.load(name)
        target = setup.target
        feats = Features.for_system(setup.config.target.features, target)
        psi = np.random.default_rng(0).standard_normal(feats.n_features)
        policy = GreedyPolicy(target, feats, psi, gamma=setup.config.gamma)
        starts, horizon = setup.evaluation_starts(0), setup.horizon(target)
        per = {f: np.inf for f in factors}
        for _ in range(repeats):
            for f in factors:
                batch = np.tile(starts, (int(np.ceil(f)), 1))[: int(len(starts) * f)]
                _, t = timed(rollout, target, policy, batch, horizon)
                per[f] = min(per[f], t / f)
        best = min(per.values())
        gains[name] = (best / per[1], best / per[0.2])
        print(
            f"[roll-out floor] {name}, {horizon} steps, seconds per {len(starts)} starts: "
            + ", ".join(f"{f}x {per[f]:.3f}" for f in factors)
            + f" (relative to 1x: {', '.join(f'{per[f] / per[1]:.2f}' for f in factors)})"
        )
    cp = CartPole()
    x = cp.sample_states(np.random.default_rng(0), 2000).T.copy()
    u = np.full(2000, 10.0)
    t_trig = min(timed(lambda: (np.sin(x[0]), np.cos(x[0])))[1] for _ in range(200))
    t_f = min(timed(cp.derivatives, x, u)[1] for _ in range(200))
    print(
        f"[roll-out floor] cart-pole dynamics at 2000 states (one evaluation step's "
        f"successors): libm's sin + cos {t_trig * 1e6:.0f} us of {t_f * 1e6:.0f} us "
        f"({t_trig / t_f:.0%}), fixed by the arithmetic"
    )
    if grid_wall is not None and shares is not None:
        # the most any experiment gains, for every stage: a lower bound, not an estimate
        gain, gain_monitor = (min(g[i] for g in gains.values()) for i in (0, 1))
        cpu = sum(shares.values())
        left = sum(
            v * (gain_monitor if k == "alg4_monitor_seconds" else gain) for k, v in shares.items()
        )
        print(
            f"[roll-out floor] the grid with every stage at the best batch's cost per start "
            f"(x{gain:.2f}, the monitor x{gain_monitor:.2f}): >= {grid_wall * left / cpu:.1f} s "
            f"of its {grid_wall:.1f} s (goal 30 s)"
        )


def main():
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="smaller sizes, 2 seeds")
    a = ap.parse_args()
    ok = bench_matching(2000 if a.quick else 10000)
    ok &= bench_chi(10000 if a.quick else 100000)
    bench_lwr()
    wall, shares = bench_grid(2 if a.quick else 10)
    bench_rollout_floor(wall, shares)
    return 0 if ok and wall <= 60 else 1


if __name__ == "__main__":
    sys.exit(main())
