"""`cst-ros speedup`: the paper's convergence-time experiment (Sections 6.1.3 and 6.2.3).

Algorithm 4 from 7000 initial points, transfer (pi_tr roll-outs) against each baseline
(random-policy roll-outs, uniform states), on every seed: rounds and seconds until the
greedy policy is near-optimal, as a time-to-event question (``core.time_to_event``).
Near-optimal = monitor reward >= 0.95 x R_ref, the reward of a reference controller
independent of the arms (``core.reference``) on the same monitor states.  Per arm: the
fraction of runs near-optimal by round k and by second t (Kaplan-Meier-style step curves)
and the restricted mean time to near-optimal (RMST; a run that never gets there counts at
the budget: the round cap, or the longest run in seconds).  Per baseline: the paired RMST
ratio baseline / transfer with a 95 % CI and a one-sided p-value, its sensitivity to the
budget (round cap halved and doubled), the paired ratio over the seeds where both reached
it, and as before the same against 0.95 x the best arm of the seed.
The paper reports 4.5x (double mass) and 6.3x (cart-pole).
"""

import argparse
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from .cli import command
from .core.evaluation import METRIC_LABEL, NEAR_OPTIMAL_FRACTION
from .core.experiment import ARMS, transfer_overhead_seconds
from .core.time_to_event import RMST_ESTIMATOR, arm_time_to_event, rmst_speedups
from .plotting import pyplot
from .table1 import (
    ARM_STYLES,
    check_grid_arguments,
    check_sample_count,
    end_early,
    finish,
    format_references,
    format_speedups,
    grid_document,
    grid_parser,
    run_rows,
    save,
    speedup_entries,
    write_outputs,
)

SCHEMA_VERSION = 2
BUDGET_FACTORS = (0.5, 2.0)  # the round cap halved and doubled (budget sensitivity)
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
    "near_optimal_reference_kind",
    "reference_kind",
    "reference_reward",
    "reference_evaluation_reward",
    "alg4_max_outer",
    "alg4_rounds_to_reference",
    "alg4_seconds_to_reference",
    "alg4_monitor_rewards",
    "alg4_round_seconds",
    "alg4_changed_shares",
)


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = grid_parser(
        "cst-ros speedup",
        "The paper's speed-up experiment offline: Algorithm 4 from N initial points, transfer "
        "vs each baseline, rounds and seconds to a near-optimal policy, paired geometric-mean "
        "speed-up with 95 % CI.",
        "write the speed-ups and per-seed rows as JSON",
        "write reward vs seconds and vs rounds",
    )
    p.add_argument(
        "--points",
        type=int,
        default=7000,
        help="initial points of Algorithm 4 (default 7000, as the paper)",
    )
    a = p.parse_args(argv)
    check_grid_arguments(p, a)
    check_sample_count(p, "--points", a.points)
    return a


def format_rows(rows: list[dict[str, Any]]) -> str:
    lines = [
        f"{'experiment':<18} | {'seed':>4} | {'arm':<11} | {'A4 reward':>9} | {'rounds':>6} | "
        f"{'stop':<11} | {'R_ref':>6} | {'rounds→ref':>10} | {'s→ref':>7} | "
        f"{'rounds→near':>11} | {'s→near':>8} | {'total s':>8}"
    ]

    def num(v, fmt="{}"):
        return "-" if v is None else fmt.format(v)

    for r in rows:
        lines.append(
            f"{r['experiment']:<18} | {r['seed']:>4} | {r['arm']:<11} | "
            f"{r['alg4_' + r['score_metric']]:>9.2f} | {r['alg4_iterations']:>6} | "
            f"{r['alg4_stop_reason']:<11} | {num(r.get('reference_reward'), '{:.2f}'):>6} | "
            f"{num(r.get('alg4_rounds_to_reference')):>10} | "
            f"{num(r.get('alg4_seconds_to_reference'), '{:.3f}'):>7} | "
            f"{num(r['alg4_rounds_to_near_optimal']):>11} | "
            f"{num(r['alg4_seconds_to_near_optimal'], '{:.3f}'):>8} | "
            f"{r['alg4_total_seconds']:>8.3f}"
        )
    return "\n".join(lines)


def format_time_to_event(entries: list[dict[str, Any]]) -> str:
    """Per experiment and arm: runs near-optimal within the budget and the RMSTs."""
    lines = [
        "\ntime to near-optimal (0.95 x R_ref) per arm: reached within the budget, "
        "restricted mean time (RMST; never reached = the budget)"
    ]
    for e in entries:
        lines.append(
            f"  {e['experiment']:<18} n={e['samples']:<6} {e['arm']:<11} reached "
            f"{e['reached']:>2}/{e['runs']:<3} RMST {e['rmst_rounds']:6.2f} of "
            f"{e['budget_rounds']} rounds, {e['rmst_seconds']:6.3f} of "
            f"{e['budget_seconds']:.3f} s"
        )
    return "\n".join(lines)


def format_sensitivity(base: list[dict[str, Any]], other: list[dict[str, Any]]) -> str:
    """The RMST ratios at every budget factor, one line per experiment, baseline, metric."""
    lines = [
        "\nbudget sensitivity: RMST ratio baseline / transfer with the round cap x "
        + ", x".join(f"{f:g}" for f in sorted((1.0, *BUDGET_FACTORS)))
        + " (seconds: the longest run within that cap; * = not exact, runs stopped at "
        "the cap would have gone on)"
    ]
    key = lambda s: (s["experiment"], s["samples"], s["baseline"], s["metric"])  # noqa: E731
    groups = {}
    for s in base + other:
        if s["metric"].startswith("rmst_"):
            groups.setdefault(key(s), []).append(s)
    for (exp, n, b, m), entries in groups.items():
        cells = []
        for s in sorted(entries, key=lambda s: s["budget_factor"]):
            budget = f"{s['budget']:g}" if m == "rmst_rounds" else f"{s['budget']:.2f} s"
            ci = "" if s["ci95_low"] is None else f" [{s['ci95_low']:.2f}, {s['ci95_high']:.2f}]"
            star = "" if s["exact"] else "*"
            cells.append(
                f"x{s['budget_factor']:g} ({budget}): {s['geomean']:.2f}x{ci} "
                f"p={s['p_value']:.2g}{star}"
            )
        lines.append(f"  {exp:<18} n={n:<6} vs {b:<11} {m:<12} " + "; ".join(cells))
    return "\n".join(lines)


def _curve(row):
    """(seconds (k,), rounds (k,), rewards (k,)) of one run's greedy policy per round; the
    seconds count what its time to near-optimal counts (chi, pi_tr and the guard)."""
    t = np.asarray(row["alg4_round_seconds"]) + transfer_overhead_seconds(row)
    return t, np.arange(1, t.size + 1), np.asarray(row["alg4_monitor_rewards"])


def figure(rows: list[dict[str, Any]], time_to_event: list[dict[str, Any]] | None = None) -> Any:
    """The speed-up figure: per experiment (a row of panels), the greedy policy's monitor
    reward vs seconds and vs rounds (every arm, median and inter-quartile band over seeds,
    a run's value is its last round's; dotted: 0.95 x the mean R_ref), then the fraction
    of runs near-optimal by second t and by round k (``time_to_event`` entries, default
    ``arm_time_to_event(rows)``: Kaplan-Meier-style step curves up to the budget)."""
    plt = pyplot()
    tte = arm_time_to_event(rows) if time_to_event is None else time_to_event
    exps = list(dict.fromkeys(r["experiment"] for r in rows))
    fig, axes = plt.subplots(len(exps), 4, figsize=(21, 3.9 * len(exps)), squeeze=False)
    for (ax_t, ax_k, ax_rt, ax_rk), exp in zip(axes, exps):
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
            e = next((e for e in tte if e["experiment"] == exp and e["arm"] == arm), None)
            if e is None:
                continue
            for m, ax in (("seconds", ax_rt), ("rounds", ax_rk)):
                c = e[f"curve_{m}"]
                ax.plot(
                    c["t"],
                    c["fraction"],
                    style if m == "rounds" else style[1:],
                    drawstyle="steps-post",
                    label=f"{arm}: {e['reached']}/{e['runs']}, RMST {e[f'rmst_{m}']:.3g}",
                )
        refs = [r["reference_reward"] for r in runs if r.get("reference_reward") is not None]
        kind = next((r["reference_kind"] for r in runs if r.get("reference_kind")), None)
        metric = METRIC_LABEL[runs[0]["score_metric"]]
        for ax in (ax_t, ax_k):
            if refs:
                ax.axhline(
                    NEAR_OPTIMAL_FRACTION * float(np.mean(refs)),
                    color="0.4",
                    ls=":",
                    lw=1,
                    label=f"{NEAR_OPTIMAL_FRACTION:g} x R_ref ({kind})",
                )
            ax.set_ylabel(f"monitor {metric}")
        ax_t.set_xlabel("wall seconds (transfer, guarded: incl. chi, pi_tr and the guard)")
        ax_k.set_xlabel("Algorithm 4 rounds")
        budget = next((e for e in tte if e["experiment"] == exp), None)
        ax_rt.set_xlabel(
            "wall seconds"
            + (
                ""
                if budget is None
                else f" (budget: longest run, {budget['budget_seconds']:.2f} s)"
            )
        )
        ax_rk.set_xlabel(
            "Algorithm 4 rounds"
            + ("" if budget is None else f" (budget: round cap {budget['budget_rounds']})")
        )
        for ax in (ax_rt, ax_rk):
            ax.set_ylabel(f"runs with monitor reward >= {NEAR_OPTIMAL_FRACTION:g} x R_ref")
            ax.set_ylim(-0.03, 1.03)
        for ax in (ax_t, ax_k, ax_rt, ax_rk):
            ax.set_title(exp)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    return fig


def plot(
    rows: list[dict[str, Any]],
    path: str | os.PathLike,
    time_to_event: list[dict[str, Any]] | None = None,
) -> None:
    """``figure(rows, time_to_event)`` saved as ``path``."""
    save(figure(rows, time_to_event), path)


@command("cst-ros speedup")
def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    t0 = time.perf_counter()
    run = run_rows(args, "speedup", [args.points])
    rows = [{k: r[k] for k in ROW_KEYS if k in r} for r in run.rows]
    references, wall = run.references, run.wall
    if run.grid.interrupted or not rows:
        run.rows = rows  # as this command writes them
        return end_early("speedup", SCHEMA_VERSION, args, run, points=args.points)
    result = speedup_entries(rows)
    tte = arm_time_to_event(rows)
    sensitivity = [s for f in BUDGET_FACTORS for s in rmst_speedups(rows, budget_factor=f)]
    print(format_rows(rows))
    print("\n" + format_references(references))
    print(format_time_to_event(tte))
    print(
        f"\nspeed-up to a near-optimal policy at {args.points} initial points, baseline / transfer"
    )
    print("\n".join(format_speedups(result, PAPER_SPEEDUP)))
    print(format_sensitivity(result, sensitivity))
    total = time.perf_counter() - t0
    print(
        f"\nwall time: {wall:.1f} s ({len(rows)} runs), reference controllers "
        f"{sum(r['seconds'] for r in references.values()):.1f} s, command {total:.1f} s"
    )
    doc = grid_document(
        "speedup",
        SCHEMA_VERSION,
        args,
        run,
        points=args.points,
        arms=list(ARMS),
        paper_speedup=PAPER_SPEEDUP,
        near_optimal={
            "fraction": NEAR_OPTIMAL_FRACTION,
            "reference": "reference_reward: the reference controller's monitor reward",
            "rmst_estimator": RMST_ESTIMATOR,
        },
        speedup=result,
        budget_sensitivity=sensitivity,
        time_to_event=tte,
        rows=rows,
    )
    write_outputs(args, doc, lambda path: plot(rows, path, tte))
    return finish("speedup", args, run, doc)
