"""`cst-ros speedup`: the paper's convergence-time experiment (Sections 6.1.3 and 6.2.3).

Algorithm 4 from 7000 initial points, transfer (pi_tr roll-outs) against each baseline
(random-policy roll-outs, uniform states), on every seed: rounds and seconds until the
greedy policy is near-optimal (0.95 x the best monitor reward any arm of the seed
reaches), and their paired geometric-mean ratio baseline / transfer with a 95 % CI.
The paper reports 4.5x (double mass) and 6.3x (cart-pole).
"""

import argparse
import os
import platform
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from .core.evaluation import METRIC_LABEL
from .core.experiment import ARMS, speedups, transfer_overhead_seconds
from .plotting import pyplot
from .table1 import (
    ARM_STYLES,
    add_grid_arguments,
    check_grid_arguments,
    format_speedup,
    run_rows,
    save,
    write_outputs,
)

SCHEMA_VERSION = 1
PAPER_SPEEDUP = {"mass_spring": 4.5, "pendulum_cartpole": 6.3}
ROW_KEYS = (
    "experiment",
    "seed",
    "samples",
    "arm",
    "score_metric",
    "alg4_final_reward",
    "fixed_final_reward",
    "alg4_mean_reward",
    "alg4_return",
    "fixed_return",
    "alg4_iterations",
    "alg4_stop_reason",
    "alg4_rounds_to_near_optimal",
    "alg4_seconds_to_near_optimal",
    "alg4_seconds",
    "alg4_prior_seconds",
    "alg4_total_seconds",
    "pi_tr_seconds",
    "guard_seconds",  # guarded arm only, as its guard_chose
    "guard_chose",
    "near_optimal_reference",
    "alg4_monitor_rewards",
    "alg4_round_seconds",
    "alg4_changed_shares",
)


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="cst-ros speedup",
        description="The paper's speed-up experiment offline: Algorithm 4 from N initial "
        "points, transfer vs each baseline, rounds and seconds to a "
        "near-optimal policy, paired geometric-mean speed-up with 95 % CI.",
    )
    add_grid_arguments(
        p, "write the speed-ups and per-seed rows as JSON", "write reward vs seconds and vs rounds"
    )
    p.add_argument(
        "--points",
        type=int,
        default=7000,
        help="initial points of Algorithm 4 (default 7000, as the paper)",
    )
    a = p.parse_args(argv)
    check_grid_arguments(p, a)
    if a.points < 1:
        p.error("--points must be >= 1")
    return a


def format_rows(rows: list[dict[str, Any]]) -> str:
    lines = [
        f"{'experiment':<18} | {'seed':>4} | {'arm':<11} | {'A4 reward':>9} | {'rounds':>6} | "
        f"{'stop':<11} | {'rounds→near':>11} | {'s→near':>8} | {'total s':>8}"
    ]
    for r in rows:
        rn, sn = r["alg4_rounds_to_near_optimal"], r["alg4_seconds_to_near_optimal"]
        lines.append(
            f"{r['experiment']:<18} | {r['seed']:>4} | {r['arm']:<11} | "
            f"{r['alg4_' + r['score_metric']]:>9.2f} | {r['alg4_iterations']:>6} | "
            f"{r['alg4_stop_reason']:<11} | {'-' if rn is None else rn:>11} | "
            f"{'-' if sn is None else f'{sn:.3f}':>8} | {r['alg4_total_seconds']:>8.3f}"
        )
    return "\n".join(lines)


def _curve(row):
    """(seconds (k,), rounds (k,), rewards (k,)) of one run's greedy policy per round; the
    seconds count what its time to near-optimal counts (chi, pi_tr and the guard)."""
    t = np.asarray(row["alg4_round_seconds"]) + transfer_overhead_seconds(row)
    return t, np.arange(1, t.size + 1), np.asarray(row["alg4_monitor_rewards"])


def plot(rows: list[dict[str, Any]], path: str | os.PathLike) -> None:
    """Per experiment: the greedy policy's monitor reward vs seconds and vs rounds, every
    arm, median and inter-quartile band over seeds (a run's value is its last round's)."""
    plt = pyplot()
    exps = list(dict.fromkeys(r["experiment"] for r in rows))
    fig, axes = plt.subplots(len(exps), 2, figsize=(11, 3.8 * len(exps)), squeeze=False)
    for (ax_t, ax_k), exp in zip(axes, exps):
        runs = [r for r in rows if r["experiment"] == exp]
        t_max = max(_curve(r)[0][-1] for r in runs)
        k_max = max(r["alg4_iterations"] for r in runs)
        grids = {0: np.linspace(0, t_max, 300), 1: np.arange(1, k_max + 1)}
        for arm, style in ARM_STYLES.items():
            mine = [r for r in runs if r["arm"] == arm]
            if not mine:
                continue
            for axis, ax in ((0, ax_t), (1, ax_k)):
                g = grids[axis]
                vals = np.full((len(mine), g.size), np.nan)
                for i, r in enumerate(mine):
                    c = _curve(r)
                    idx = np.searchsorted(c[axis], g, side="right") - 1
                    vals[i, idx >= 0] = c[2][idx[idx >= 0]]  # a stopped run keeps its policy
                # drawn where at least half of the runs have a policy
                ok = np.sum(~np.isnan(vals), axis=0) >= max(1, len(mine) // 2)
                if not ok.any():
                    continue
                lo, med, hi = np.nanpercentile(vals[:, ok], (25, 50, 75), axis=0)
                # markers only per round: on the seconds grid they would hide the bands
                (line,) = ax.plot(
                    g[ok], med, style if axis else style[1:], label=arm, drawstyle="steps-post"
                )
                ax.fill_between(g[ok], lo, hi, alpha=0.2, color=line.get_color(), step="post")
        ax_t.set_xlabel("wall seconds (transfer, guarded: incl. chi, pi_tr and the guard)")
        ax_k.set_xlabel("Algorithm 4 rounds")
        for ax in (ax_t, ax_k):
            ax.set_ylabel(f"monitor {METRIC_LABEL[runs[0]['score_metric']]}")
            ax.set_title(exp)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    save(fig, path)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    run = run_rows(args, "speedup", [args.points])
    if run is None:
        return 2
    params, seeds, rows, wall = run
    rows = [{k: r[k] for k in ROW_KEYS if k in r} for r in rows]
    result = speedups(rows)
    print(format_rows(rows))
    print(
        f"\nspeed-up to a near-optimal policy at {args.points} initial points, baseline / "
        f"transfer (paired geometric mean, 95% CI, seeds where both reached it):"
    )
    for s in result:
        paper = PAPER_SPEEDUP.get(s["experiment"])
        print("  " + format_speedup(s) + (f"   (paper: {paper}x)" if paper else ""))
    print(f"\nwall time: {wall:.1f} s ({len(rows)} runs)")
    doc = {
        "schema_version": SCHEMA_VERSION,
        "command": "speedup",
        "experiments": {p.experiment: p.to_dict() for p in params},
        "overrides": args.set,
        "seeds": list(seeds),
        "points": args.points,
        "arms": list(ARMS),
        "wall_seconds": wall,
        "paper_speedup": PAPER_SPEEDUP,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "speedup": result,
        "rows": rows,
    }
    write_outputs(args, doc, lambda path: plot(rows, path))
    return 0
