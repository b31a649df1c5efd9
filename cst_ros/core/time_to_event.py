"""Time to a near-optimal policy as a time-to-event question (claim C2).

A run of Algorithm 4 either reaches a near-optimal greedy policy at some round k (after
t seconds) or never does.  A run that stops (by its Psi or policy test) without getting
there keeps its last policy, so it is known *not* to have reached the event at every time
up to the budget: it is not lost to follow-up, it is censored at the budget.  The tools:

``reached_curve``        Kaplan-Meier estimate of the fraction of runs that reached the
                         event by time t (a step curve), with per-run censoring times
                         (default: every run censored at the budget, where the estimate
                         is the plain fraction of runs that reached it by t).
``restricted_mean``      the restricted mean time to the event (RMST) within a budget tau:
                         the area under the Kaplan-Meier survival curve on [0, tau]; with
                         no censoring before tau it is mean(min(T_i, tau)), i.e. a run that
                         never gets there counts at the budget.
``restricted_times``     min(T_i, tau) per run: each run's contribution to the RMST.
``paired_rmst_ratio``    the paired ratio baseline / transfer of the per-seed restricted
                         times, its geometric mean, a 95 % Student-t interval on the log
                         ratios and the one-sided paired sign-flip permutation p-value.
``sign_flip_p_value``    that permutation test.

Row-level (rows of ``cst-ros table1`` / ``speedup`` with the reference fields filled in
by ``reference.add_reference``):

``arm_time_to_event``    per experiment x samples x arm: reached counts, RMST and the step
                         curves in rounds and in seconds.
``rmst_speedups``        per experiment x samples x baseline: the paired RMST ratio entries
                         (``metric`` ``rmst_rounds`` / ``rmst_seconds``).

Budgets: in rounds the round cap of Algorithm 4 (``alg4_max_outer``); in seconds the
longest run of the experiment (every arm and seed at that sample count, each run's seconds
counting chi, pi_tr and the guard as its time to near-optimal does).  ``budget_factor``
scales the round cap (halved: floor(cap / 2), runs truncated there, exactly what a run
with that cap would have done since a run's rounds do not depend on its cap; doubled:
exact only if no run stopped at the cap, which ``runs_at_cap`` reports).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .evaluation import confidence_interval

# what the paired RMST ratio is (the JSON entries carry it)
RMST_ESTIMATOR = (
    "geometric mean over seeds of min(T_baseline, tau) / min(T_transfer, tau), "
    "Student-t 95% interval on the log ratios; p: one-sided paired sign-flip permutation "
    "test of the log ratios (exact up to 16 seeds)"
)
EXACT_SIGN_FLIPS = 16  # up to this many pairs the permutation test enumerates 2^n flips
RANDOM_SIGN_FLIPS = 100_000


def _event_times(times: ArrayLike) -> np.ndarray:
    """Times (n,) as floats, None / NaN (never reached) as +inf."""
    t = np.array([np.inf if v is None else v for v in np.ravel(times)], dtype=np.float64)
    t[np.isnan(t)] = np.inf
    if np.any(t < 0):
        raise ValueError("times: must be >= 0 (None or inf for never)")
    return t


def _budget(budget: float) -> float:
    tau = float(budget)
    if not math.isfinite(tau) or tau <= 0:
        raise ValueError(f"budget: expected a finite value > 0, got {budget!r}")
    return tau


def _kaplan_meier(times, budget, censored_at):
    """(event times u (m,), survival S(u) (m,), n) of the KM estimate on [0, budget]."""
    t = _event_times(times)
    tau = _budget(budget)
    if t.size == 0:
        raise ValueError("times: at least one run is needed")
    c = np.full(t.shape, tau) if censored_at is None else _event_times(censored_at)
    if c.shape != t.shape:
        raise ValueError(f"censored_at: expected shape {t.shape}, got {c.shape}")
    end = np.minimum(c, tau)
    observed = t <= end
    follow_up = np.sort(np.where(observed, t, end))
    u, d = np.unique(t[observed], return_counts=True)
    at_risk = t.size - np.searchsorted(follow_up, u, side="left")
    return u, np.cumprod(1.0 - d / at_risk), t.size


def reached_curve(
    times: ArrayLike, budget: float, censored_at: ArrayLike | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Kaplan-Meier estimate of the fraction of runs that reached the event by time t.

    Parameters
    ----------
    times : (n,) array-like
        Each run's time to the event (rounds or seconds); None, NaN or inf where the run
        never reached it.
    budget : float > 0
        The end of observation tau: events after it are not counted.
    censored_at : (n,) array-like, optional
        Each run's censoring time (observation ended without the event); default: every
        run is observed up to ``budget``.

    Returns
    -------
    t : (m + 2,) ndarray
        Step positions: 0, the distinct event times <= tau in increasing order, tau.
    fraction : (m + 2,) ndarray
        The estimate 1 - S(t) from each position on (a right-continuous step function,
        matplotlib's ``drawstyle="steps-post"``): 0 at t = 0 unless events happen at 0,
        the last value repeated at tau.  Without censoring before tau each height is
        (runs reached by then) / n.
    """
    u, s, _ = _kaplan_meier(times, budget, censored_at)
    tau = _budget(budget)
    if u.size and u[0] == 0:
        t, f = np.concatenate([u, [tau]]), 1.0 - np.concatenate([s, s[-1:]])
    else:
        last = s[-1:] if s.size else np.ones(1)
        t = np.concatenate([[0.0], u, [tau]])
        f = 1.0 - np.concatenate([[1.0], s, last])
    return t, f


def restricted_mean(
    times: ArrayLike, budget: float, censored_at: ArrayLike | None = None
) -> float:
    """The restricted mean time to the event within ``budget`` (RMST).

    The area under the Kaplan-Meier survival curve S(t) = 1 - ``reached_curve`` on
    [0, tau].  Without censoring before tau this is ``mean(min(T_i, tau))``: a run that
    never reaches the event counts at the budget.

    Parameters
    ----------
    times, budget, censored_at : as ``reached_curve``.

    Returns
    -------
    float in [0, budget].
    """
    tau = _budget(budget)
    u, s, _ = _kaplan_meier(times, tau, censored_at)
    edges = np.concatenate([[0.0], u, [tau]])
    heights = np.concatenate([[1.0], s])
    return float(np.sum(heights * np.diff(edges)))


def restricted_times(times: ArrayLike, budget: float) -> np.ndarray:
    """min(T_i, tau) per run (n,): each run's contribution to the RMST (never: tau)."""
    return np.minimum(_event_times(times), _budget(budget))


def sign_flip_p_value(differences: ArrayLike, seed: int = 0) -> float:
    """One-sided p-value of a paired sign-flip permutation test that the mean is > 0.

    Under the null hypothesis the two members of each pair are exchangeable, so each
    difference is as likely to have either sign.  The statistic is the sum of the
    differences; the p-value is the share of the 2^n sign assignments (all of them for n
    <= 16, else 100 000 drawn with ``seed``, counting the observed one) whose sum is at
    least the observed one.  Zero differences do not change under a flip: all zero gives
    1.  With n pairs the smallest possible p-value is 2^-n (0.00098 for 10 seeds).

    Parameters
    ----------
    differences : (n,) array-like of finite floats, n >= 1.
    seed : int, the random flips' seed when n > 16.

    Returns
    -------
    float in (0, 1].
    """
    d = np.asarray(differences, dtype=np.float64).ravel()
    if d.size == 0 or not np.all(np.isfinite(d)):
        raise ValueError("differences: expected at least one finite value")
    observed = d.sum()
    tol = 1e-9 * max(1.0, float(np.abs(d).sum()))
    if d.size <= EXACT_SIGN_FLIPS:
        bits = (np.arange(2**d.size)[:, None] >> np.arange(d.size)) & 1
        sums = (1.0 - 2.0 * bits) @ d
        return float(np.mean(sums >= observed - tol))
    rng = np.random.default_rng(seed)
    signs = rng.choice((-1.0, 1.0), size=(RANDOM_SIGN_FLIPS, d.size))
    hits = int(np.sum(signs @ d >= observed - tol))
    return (1 + hits) / (1 + RANDOM_SIGN_FLIPS)


def paired_rmst_ratio(
    baseline: ArrayLike, transfer: ArrayLike, budget: float, level: float = 0.95
) -> dict[str, Any]:
    """The paired ratio baseline / transfer of restricted times to the event, over seeds.

    Estimator: per seed i the ratio r_i = min(T_b,i, tau) / min(T_tr,i, tau) of the two
    arms' restricted times (a run that never gets there counts at tau), ``geomean`` =
    exp(mean log r_i) with a Student-t interval on the log r_i.  Why: the arms of a seed
    share its random streams (start and monitor states, chi's transitions), so the seed is
    the unit and the per-seed ratio removes the seed-to-seed spread; on the log scale a
    ratio and its inverse are symmetric; and it is the estimator of the paired speed-up
    over both-reached seeds, so the two read the same way.  Restricted times lie in
    (0, tau], so every log ratio is finite (|log r_i| <= log(tau / shortest time)).  The
    interval is Student-t rather than a bootstrap because with 10 seeds a percentile
    bootstrap is known to be too narrow.  When every seed gives the same ratio (e.g. the
    baseline never reaches it and transfer always at the same round) the interval has
    zero width: the ratio is then set by the budget (see the budget sensitivity).
    ``p_value``: ``sign_flip_p_value`` of the log ratios ("transfer reaches it sooner").

    Parameters
    ----------
    baseline, transfer : (n,) array-like
        The two arms' times to the event per seed, paired by position (None / inf:
        never); every time must be > 0.
    budget : float > 0, tau.
    level : float, the interval's confidence level.

    Returns
    -------
    dict with ``seeds`` (n), ``budget``, ``geomean``, ``ci95_low``, ``ci95_high`` (None for
    one seed), ``p_value``, ``rmst_baseline`` and ``rmst_transfer`` (the arms' RMSTs),
    ``reached_baseline`` and ``reached_tl`` (runs that reached it by tau).
    """
    tau = _budget(budget)
    tb, ta = _event_times(baseline), _event_times(transfer)
    if tb.shape != ta.shape or tb.size == 0:
        raise ValueError(
            f"baseline, transfer: expected two non-empty arrays of one shape, got "
            f"{tb.shape} and {ta.shape}"
        )
    rb, ra = restricted_times(tb, tau), restricted_times(ta, tau)
    if np.any(rb <= 0) or np.any(ra <= 0):
        raise ValueError("times: a ratio needs times > 0")
    logs = np.log(rb) - np.log(ra)
    mean, half = confidence_interval(logs, level)
    out = {
        "seeds": int(tb.size),
        "budget": tau,
        "geomean": float(np.exp(mean)),
        "ci95_low": None,
        "ci95_high": None,
        "p_value": sign_flip_p_value(logs),
        "rmst_baseline": float(rb.mean()),
        "rmst_transfer": float(ra.mean()),
        "reached_baseline": int(np.sum(tb <= tau)),
        "reached_tl": int(np.sum(ta <= tau)),
    }
    if half == half:  # one seed has no interval
        out["ci95_low"], out["ci95_high"] = float(np.exp(mean - half)), float(np.exp(mean + half))
    return out


# -- rows -------------------------------------------------------------------------------
REFERENCE_KEYS = {"rounds": "alg4_rounds_to_reference", "seconds": "alg4_seconds_to_reference"}


def _groups(rows):
    """{(experiment, samples): [rows]} of the rows with the reference fields, in order."""
    out = {}
    for r in rows:
        if r.get("alg4_max_outer") is not None and REFERENCE_KEYS["rounds"] in r:
            out.setdefault((r["experiment"], r["samples"]), []).append(r)
    return out


def _run_seconds(row, rounds):
    """The run's seconds (as its time to near-optimal counts them) after ``rounds``."""
    k = min(rounds, len(row["alg4_round_seconds"]))
    if k == len(row["alg4_round_seconds"]):
        return float(row["alg4_total_seconds"])
    extra = row["alg4_total_seconds"] - row["alg4_seconds"]  # chi, pi_tr and the guard
    return float(row["alg4_round_seconds"][k - 1] + extra)


def group_budgets(rows: Sequence[Mapping[str, Any]], budget_factor: float = 1.0) -> dict:
    """The budgets of one experiment x samples group of rows.

    Returns a dict: ``rounds`` = floor(budget_factor x the round cap) (at least 1),
    ``seconds`` = the longest run of the group with its rounds truncated there,
    ``runs_at_cap`` = runs stopped by the cap (``max_outer``), ``exact``: whether the
    recorded runs determine every time within these budgets (always for a factor <= 1;
    for a larger factor only if no run stopped at the cap, since such a run would have
    gone on).
    """
    caps = {int(r["alg4_max_outer"]) for r in rows}
    if len(caps) != 1:
        raise ValueError(f"alg4_max_outer: the rows of one group differ ({sorted(caps)})")
    cap = caps.pop()
    rounds = max(1, int(math.floor(budget_factor * cap)))
    at_cap = sum(r["alg4_stop_reason"] == "max_outer" for r in rows)
    return {
        "rounds": rounds,
        "seconds": max(_run_seconds(r, rounds) for r in rows),
        "round_cap": cap,
        "budget_factor": float(budget_factor),
        "runs_at_cap": int(at_cap),
        "exact": bool(budget_factor <= 1 or at_cap == 0),
    }


def row_times(row: Mapping[str, Any], rounds_budget: int) -> tuple[float, float]:
    """(rounds, seconds) to the reference's near-optimal of one run, inf where it never
    got there within ``rounds_budget`` rounds."""
    k = row[REFERENCE_KEYS["rounds"]]
    if k is None or k > rounds_budget:
        return math.inf, math.inf
    return float(k), float(row[REFERENCE_KEYS["seconds"]])


def arm_time_to_event(
    rows: Sequence[Mapping[str, Any]], budget_factor: float = 1.0
) -> list[dict[str, Any]]:
    """Per experiment x samples x arm: the time-to-event view of its runs.

    Returns entries with ``experiment``, ``samples``, ``arm``, ``runs``, ``reached``,
    ``reference_kind``, and per metric m in (rounds, seconds): ``budget_<m>``,
    ``rmst_<m>`` and ``curve_<m>`` = {"t": [...], "fraction": [...]} (``reached_curve``).
    Rows without the reference fields are left out.
    """
    out = []
    for (exp, n), group in _groups(rows).items():
        b = group_budgets(group, budget_factor)
        for arm in dict.fromkeys(r["arm"] for r in group):
            mine = [r for r in group if r["arm"] == arm]
            times = np.array([row_times(r, b["rounds"]) for r in mine])
            entry = {
                "experiment": exp,
                "samples": n,
                "arm": arm,
                "runs": len(mine),
                "reached": int(np.isfinite(times[:, 0]).sum()),
                "reference_kind": mine[0].get("reference_kind"),
                "budget_factor": b["budget_factor"],
                "exact": b["exact"],
            }
            for j, m in enumerate(("rounds", "seconds")):
                t, f = reached_curve(times[:, j], b[m])
                entry[f"budget_{m}"] = b[m]
                entry[f"rmst_{m}"] = restricted_mean(times[:, j], b[m])
                entry[f"curve_{m}"] = {"t": t.tolist(), "fraction": f.tolist()}
            out.append(entry)
    return out


def rmst_speedups(
    rows: Sequence[Mapping[str, Any]],
    arm: str = "transfer",
    baselines: Sequence[str] = ("no_transfer", "uniform"),
    budget_factor: float = 1.0,
) -> list[dict[str, Any]]:
    """Per experiment x samples x baseline: ``paired_rmst_ratio`` baseline / ``arm`` in
    rounds (``metric`` ``rmst_rounds``, budget = the round cap x ``budget_factor``) and in
    seconds (``rmst_seconds``, budget = the longest run), over the seeds both arms have.

    Each entry: ``experiment``, ``samples``, ``baseline``, ``metric``, ``near_optimal``
    ("reference"), ``reference_kind``, ``budget``, ``budget_factor``, ``round_cap``,
    ``runs_at_cap``, ``exact``, ``seeds``, ``reached_tl``, ``reached_baseline``,
    ``geomean``, ``ci95_low``, ``ci95_high``, ``p_value``, ``rmst_transfer``,
    ``rmst_baseline``, ``estimator``.
    """
    out = []
    for (exp, n), group in _groups(rows).items():
        b = group_budgets(group, budget_factor)
        by = {(r["arm"], r["seed"]): r for r in group}
        for base in baselines:
            seeds = sorted(s for a, s in by if a == arm and (base, s) in by)
            if not seeds:
                continue
            ta = np.array([row_times(by[(arm, s)], b["rounds"]) for s in seeds])
            tb = np.array([row_times(by[(base, s)], b["rounds"]) for s in seeds])
            for j, m in enumerate(("rounds", "seconds")):
                ratio = paired_rmst_ratio(tb[:, j], ta[:, j], b[m])
                out.append(
                    {
                        "experiment": exp,
                        "samples": n,
                        "baseline": base,
                        "metric": f"rmst_{m}",
                        "near_optimal": "reference",
                        "reference_kind": by[(arm, seeds[0])].get("reference_kind"),
                        "budget_factor": b["budget_factor"],
                        "round_cap": b["round_cap"],
                        "runs_at_cap": b["runs_at_cap"],
                        "exact": b["exact"],
                        **ratio,
                        "estimator": RMST_ESTIMATOR,
                    }
                )
    return out
