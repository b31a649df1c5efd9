#!/usr/bin/env python3
"""Issue 7, item 4: can richer features make Algorithm 1's fixed point independent of
where the samples lie?  Three stages, each writing JSON under runs/feature_study/:

  reference  V* of a target task by value iteration on a fine grid with multilinear
             interpolation (two resolutions, for a convergence check).
  represent  per feature set: number of features, Gram condition on uniform states,
             the best least-squares fit of V* (RMS on dense uniform states) and the
             final reward of that fit's greedy policy (the "representable" ceiling).
  fvi        Algorithm 1 (fixed samples) for the three sample sources -- uniform states,
             random-policy roll-outs (no_transfer), pi_tr roll-outs (transfer) -- at
             several n on held-out seeds, evaluated with the project's evaluation.

Examples (OPENBLAS_NUM_THREADS=1 is set by the script):
  python scripts/feature_study.py reference --experiment mass_spring
  python scripts/feature_study.py represent --experiment mass_spring --features quadratic hat5
  python scripts/feature_study.py fvi --experiment mass_spring --features quadratic hat5 \
      --seeds 100-109 --samples 1000 5000 10000 --workers 2

The grid V* iterates on W(s) = max_a V*(P(s, a)) at the nodes, with the reward evaluated
exactly at each successor and only W interpolated:
  W(g) = max_a [ R(P(g, a)) + gamma * W~(P(g, a)) ],   V*(s) = R(s) + gamma * W~(s),
so the sparse goal reward of the mass task is not smeared by the interpolation.  Its
greedy policy is argmax_a V*(P(s, a)), the same rule as the project's GreedyPolicy.
"""

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from cst_ros.core.evaluation import confidence_interval  # noqa: E402
from cst_ros.core.experiment import (  # noqa: E402
    _STARTS,
    Setup,
    learn_chi,
    learn_pi_tr,
    learn_source_policy,
    random_prior,
    stream,
)
from cst_ros.core.features import Features  # noqa: E402
from cst_ros.core.fitted_value_iteration import FittedValueIteration  # noqa: E402
from cst_ros.core.policies import GreedyPolicy, sample_by_policy  # noqa: E402
from cst_ros.core.reference import TensorGrid  # noqa: E402  (the multilinear grid)

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "runs", "feature_study")
# a stage id for uniform-state samples that the project's experiment.py does not use (0-7)
_UNIFORM = 100
# seed-independent streams of this study (reference fits, RMS test states)
_FIT_SEED, _TEST_SEED = 9001, 9002

# Grid of the reference V*: (low, high) per variable (None: an angle, periodic) and node
# counts at two resolutions.  The boxes are wider than the sampling boxes where the
# dynamics leave them (mass velocities, pole speed during a swing-up, cart speed).
GRIDS = {
    "mass_spring": {
        "box": [(-1.5, 3.5), (-4.5, 4.5), (-1.5, 3.5), (-4.5, 4.5)],
        "coarse": (51, 46, 16, 16),
        "fine": (81, 61, 21, 21),
    },
    "pendulum_cartpole": {
        "box": [None, (-10.0, 10.0), (-2.5, 2.5), (-5.0, 5.0)],
        "coarse": (36, 31, 11, 11),
        "fine": (60, 41, 15, 15),
    },
}


# -- reference V* ---------------------------------------------------------------------------
class ReferenceValue:
    """V* from a grid W: value(s) = R(s) + gamma W~(s); greedy policy predict(s)."""

    def __init__(self, system, gamma, grid, W):
        self.system, self.gamma, self.grid, self.W = system, gamma, grid, W

    def value(self, states):
        s = np.asarray(states, dtype=np.float64)
        return self.system.reward(s) + self.gamma * (self.grid.interpolation(s) @ self.W)

    def predict(self, states):
        s = np.asarray(states, dtype=np.float64)
        succ = self.system.successors(s)
        A, n, d = succ.shape
        q = self.value(succ.reshape(-1, d)).reshape(A, n)
        return self.system.actions[np.argmax(q, axis=0)]


def value_iteration(system, gamma, grid, tol=1e-6, max_iter=500):
    g = grid.nodes()
    succ = system.successors(g)  # (A, G, d)
    R = [system.reward(s) for s in succ]
    M = [grid.interpolation(s) for s in succ]
    W = np.zeros(grid.size)
    for it in range(1, max_iter + 1):  # noqa: B007 (returned)
        new = np.max([r + gamma * (m @ W) for r, m in zip(R, M)], axis=0)
        delta = float(np.max(np.abs(new - W)))
        W = new
        if delta <= tol:
            break
    return W, it, delta


def reference(exp, res, setup=None):
    """The reference V* of experiment ``exp`` at resolution ``res`` (cached on disk)."""
    setup = setup or Setup.load(exp)
    spec = GRIDS[exp]
    grid = TensorGrid(spec["box"], spec[res])
    path = os.path.join(OUT, f"ref_{exp}_{res}.npz")
    if os.path.exists(path):
        W = np.load(path)["W"]
    else:
        W, _, _ = value_iteration(setup.target, setup.config.gamma, grid)
        os.makedirs(OUT, exist_ok=True)
        np.savez(path, W=W)
    return ReferenceValue(setup.target, setup.config.gamma, grid, W)


def target_values(setup, ref, states, kind):
    """V* targets: the grid's ``ref.value`` or ("return") the discounted return of the grid's
    greedy policy, a near-optimal policy's exact value (a lower bound of V*)."""
    if kind == "grid":
        return ref.value(states)
    return discounted_return(setup.target, ref, states, setup.config.gamma)


def cmd_reference(args):
    setup = Setup.load(args.experiment)
    out = {"experiment": args.experiment, "resolutions": {}}
    refs = {}
    for res in ("coarse", "fine"):
        spec = GRIDS[args.experiment]
        grid = TensorGrid(spec["box"], spec[res])
        t0 = time.perf_counter()
        W, it, delta = value_iteration(setup.target, setup.config.gamma, grid)
        secs = time.perf_counter() - t0
        os.makedirs(OUT, exist_ok=True)
        np.savez(os.path.join(OUT, f"ref_{args.experiment}_{res}.npz"), W=W)
        ref = refs[res] = ReferenceValue(setup.target, setup.config.gamma, grid, W)
        finals = []
        for seed in args.seeds:
            e = setup.evaluate(setup.target, ref, setup.evaluation_starts(seed))
            finals.append(e["final_reward"])
        m, h = confidence_interval(finals)
        out["resolutions"][res] = {
            "counts": list(grid.counts),
            "nodes": grid.size,
            "iterations": it,
            "last_delta": delta,
            "seconds": secs,
            "greedy_final_reward": finals,
            "greedy_mean": m,
            "greedy_ci95": h,
        }
        print(
            f"{args.experiment} {res} {grid.counts} nodes={grid.size} it={it} "
            f"{secs:.1f}s greedy final reward {m:.3f} ± {h:.3f} (eval seeds {args.seeds})",
            flush=True,
        )
    test = setup.target.sample_states(np.random.default_rng(_TEST_SEED), 20000)
    vc, vf = refs["coarse"].value(test), refs["fine"].value(test)
    starts = setup.evaluation_starts(args.seeds[0])
    agree = float(np.mean(refs["coarse"].predict(starts) == refs["fine"].predict(starts)))
    out["coarse_vs_fine"] = {
        "rms": float(np.sqrt(np.mean((vc - vf) ** 2))),
        "max_abs": float(np.max(np.abs(vc - vf))),
        "value_std_fine": float(np.std(vf)),
        "greedy_action_agreement": agree,
    }
    # how close is the grid V* to the return its own greedy policy really earns?
    # (V^pi_ref <= V*, so a small gap bounds the grid's error from one side)
    starts = test[:2000]
    for res, ref in refs.items():
        ret = discounted_return(setup.target, ref, starts, setup.config.gamma)
        v = ref.value(starts)
        out["resolutions"][res]["return_check"] = {
            "rms_V_minus_return": float(np.sqrt(np.mean((v - ret) ** 2))),
            "mean_V_minus_return": float(np.mean(v - ret)),
        }
        print(res, json.dumps(out["resolutions"][res]["return_check"]))
    print(json.dumps(out["coarse_vs_fine"]))
    _write(f"reference_{args.experiment}.json", out)


def discounted_return(system, policy, starts, gamma, steps=80):
    """sum_t gamma^t R(s_t) of ``policy`` from ``starts`` (gamma^80 < 2e-8)."""
    s, total = np.asarray(starts, dtype=np.float64), 0.0
    for t in range(steps):
        total = total + gamma**t * system.reward(s)
        s = system.step(s, policy.predict(s))
    return total


# -- representability -------------------------------------------------------------------------
def cmd_represent(args):
    setup = Setup.load(args.experiment)
    tgt = setup.target
    ref = reference(args.experiment, "fine", setup)
    fit_states = tgt.sample_states(np.random.default_rng(_FIT_SEED), args.fit_samples)
    test = tgt.sample_states(np.random.default_rng(_TEST_SEED), 20000)
    y = target_values(setup, ref, fit_states, args.target)
    y_test = target_values(setup, ref, test, args.target)
    rows = []
    for fs in args.features:
        phi = Features.for_system(fs, tgt)
        t0 = time.perf_counter()
        P = phi(fit_states)
        G = P.T @ P / P.shape[0]
        cond = float(np.linalg.cond(G))
        psi = np.linalg.lstsq(P, y, rcond=None)[0]
        secs = time.perf_counter() - t0
        rms = float(np.sqrt(np.mean((phi(test) @ psi - y_test) ** 2)))
        pol = GreedyPolicy(tgt, phi, psi)
        finals = [
            setup.evaluate(tgt, pol, setup.evaluation_starts(s))["final_reward"]
            for s in args.seeds
        ]
        m, h = confidence_interval(finals)
        row = {
            "features": fs,
            "n_features": phi.n_features,
            "gram_cond": cond,
            "rms": rms,
            "value_std": float(np.std(y_test)),
            "greedy_final_reward": finals,
            "greedy_mean": m,
            "greedy_ci95": h,
            "fit_seconds": secs,
        }
        rows.append(row)
        print(
            f"{args.experiment:18s} {fs:14s} p={phi.n_features:5d} cond={cond:9.3g} "
            f"rms={rms:6.3f} (std V* {row['value_std']:.2f}) greedy {m:6.2f} ± {h:.2f}",
            flush=True,
        )
    _write(
        f"represent_{args.experiment}_{args.target}.json",
        {
            "experiment": args.experiment,
            "target": args.target,
            "fit_samples": args.fit_samples,
            "eval_seeds": args.seeds,
            "rows": rows,
        },
    )


# -- Algorithm 1 on three sample sources ------------------------------------------------------
ARMS = ("uniform", "no_transfer", "transfer")


def samples_for(setup, arm, n, seed, pi_tr):
    tgt = setup.target
    if arm == "uniform":  # Algorithm 1, line 1 literally
        return tgt.sample_states(stream(seed, n, _UNIFORM), n)
    L = setup.config.fvi.rollout_length
    starts = tgt.sample_states(stream(seed, n, _STARTS), -(-n // L))  # as experiment.run_arm
    prior = pi_tr if arm == "transfer" else random_prior(setup, n, seed)
    return sample_by_policy(tgt, prior, n, L, starts=starts)[0]


def run_seed(job):
    exp, seed, sample_counts, feature_sets = job
    setup = Setup.load(exp)
    tgt = setup.target
    ref = reference(exp, "fine", setup)
    src = learn_source_policy(setup, seed)
    eval_starts = setup.evaluation_starts(seed)
    ref_actions = ref.predict(eval_starts)
    rows = []
    for n in sample_counts:
        t0 = time.perf_counter()
        chi = learn_chi(setup, n, seed)
        pi_tr = learn_pi_tr(setup, chi, src.policy_, n, seed)
        pi_tr_seconds = time.perf_counter() - t0
        samples = {arm: samples_for(setup, arm, n, seed, pi_tr) for arm in ARMS}
        for fs in feature_sets:
            phi = Features.for_system(fs, tgt)
            actions = {}
            for arm in ARMS:
                S = samples[arm]
                t0 = time.perf_counter()
                fvi = FittedValueIteration(**{**setup.fvi_kwargs("target"), "features": phi})
                fvi.fit(tgt, S)
                fit_total = time.perf_counter() - t0
                t0 = time.perf_counter()
                pol = fvi.policy_
                e = setup.evaluate(tgt, pol, eval_starts)
                eval_seconds = time.perf_counter() - t0
                actions[arm] = pol.predict(eval_starts)
                rows.append(
                    {
                        "experiment": exp,
                        "seed": seed,
                        "samples": n,
                        "features": fs,
                        "arm": arm,
                        "final_reward": e["final_reward"],
                        "mean_reward": e["mean_reward"],
                        "iterations": fvi.n_iter_,
                        "converged": fvi.converged_,
                        "fit_seconds": fit_total,
                        "max_abs_value": float(np.max(np.abs(fvi.value(S)))),
                        "backup_seconds": fvi.fit_seconds_,
                        "eval_seconds": eval_seconds,
                        "agree_ref": float(np.mean(actions[arm] == ref_actions)),
                        "pi_tr_seconds": pi_tr_seconds,
                    }
                )
            for r in rows[-len(ARMS) :]:
                r["agree"] = {b: float(np.mean(actions[r["arm"]] == actions[b])) for b in ARMS}
    return rows


def run_projection_seed(job):
    """Per arm: the least-squares projection of V* onto the features *weighted by that
    arm's samples* (no Bellman iteration), its greedy policy's final reward, next to
    Algorithm 1's fixed point on the same samples.  Separates "the weighting of the
    projection" from "the projected Bellman fixed point" as causes of C1b's failure."""
    exp, seed, sample_counts, feature_sets, target = job
    setup = Setup.load(exp)
    tgt = setup.target
    ref = reference(exp, "fine", setup)
    src = learn_source_policy(setup, seed)
    eval_starts = setup.evaluation_starts(seed)
    rows = []
    for n in sample_counts:
        chi = learn_chi(setup, n, seed)
        pi_tr = learn_pi_tr(setup, chi, src.policy_, n, seed)
        for arm in ARMS:
            S = samples_for(setup, arm, n, seed, pi_tr)
            v = target_values(setup, ref, S, target)
            for fs in feature_sets:
                phi = Features.for_system(fs, tgt)
                P = phi(S)
                psi = np.linalg.lstsq(P, v, rcond=None)[0]
                e = setup.evaluate(tgt, GreedyPolicy(tgt, phi, psi), eval_starts)
                rows.append(
                    {
                        "experiment": exp,
                        "seed": seed,
                        "samples": n,
                        "features": fs,
                        "arm": arm,
                        "projection_final_reward": e["final_reward"],
                        "projection_rms_on_samples": float(np.sqrt(np.mean((P @ psi - v) ** 2))),
                    }
                )
    return rows


def cmd_project(args):
    for s in args.seeds:
        if 0 <= s <= 9:
            sys.exit("seeds 0-9 are reserved for the final report; use 100-109")
    jobs = [(args.experiment, s, args.samples, args.features, args.target) for s in args.seeds]
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        rows = [r for res in pool.map(run_projection_seed, jobs) for r in res]
    print(
        "| experiment | features | n | "
        + " | ".join(f"proj. V* on {a} samples" for a in ARMS)
        + " |"
    )
    print("|---|---|---|---|---|---|")
    keys = sorted({(r["experiment"], r["features"], r["samples"]) for r in rows})
    for k in keys:
        cells = []
        for arm in ARMS:
            vals = [
                r["projection_final_reward"]
                for r in rows
                if (r["experiment"], r["features"], r["samples"]) == k and r["arm"] == arm
            ]
            m, h = confidence_interval(vals)
            cells.append(f"{m:.2f} ± {h:.2f}")
        print(f"| {k[0]} | {k[1]} | {k[2]} | " + " | ".join(cells) + " |")
    _write(f"project_{args.experiment}_{args.target}.json", {"args": vars(args), "rows": rows})


def parse_seeds(text):
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def summarize(rows):
    groups = {}
    for r in rows:
        groups.setdefault((r["experiment"], r["features"], r["samples"]), {}).setdefault(
            r["arm"], {}
        )[r["seed"]] = r
    lines = []
    for (exp, fs, n), arms in sorted(groups.items()):
        entry = {"experiment": exp, "features": fs, "samples": n}
        for arm in ARMS:
            rs = arms[arm]
            m, h = confidence_interval([rs[s]["final_reward"] for s in sorted(rs)])
            entry[arm] = {
                "mean": m,
                "ci95": h,
                "agree_ref": float(np.mean([r["agree_ref"] for r in rs.values()])),
                "fit_seconds": float(np.mean([r["fit_seconds"] for r in rs.values()])),
                "eval_seconds": float(np.mean([r["eval_seconds"] for r in rs.values()])),
                "iterations": float(np.mean([r["iterations"] for r in rs.values()])),
                "converged": int(sum(r["converged"] for r in rs.values())),
                "diverged": int(sum(not r["max_abs_value"] <= 1e3 for r in rs.values())),
            }
        for a, b in (
            ("transfer", "no_transfer"),
            ("transfer", "uniform"),
            ("no_transfer", "uniform"),
        ):
            seeds = sorted(set(arms[a]) & set(arms[b]))
            d = [arms[a][s]["final_reward"] - arms[b][s]["final_reward"] for s in seeds]
            m, h = confidence_interval(d)
            agree = float(np.mean([arms[a][s]["agree"][b] for s in seeds]))
            entry[f"{a}-{b}"] = {"mean": m, "ci95": h, "action_agreement": agree}
        lines.append(entry)
    return lines


def print_summary(summary):
    print(
        "| experiment | features | n | uniform | no_transfer | transfer | TL−noTL | TL−unif "
        "| noTL−unif | agree TL/noTL/unif with V*-greedy | fit s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for e in summary:
        cell = lambda x: f"{x['mean']:.2f} ± {x['ci95']:.2f}"  # noqa: E731
        print(
            f"| {e['experiment']} | {e['features']} | {e['samples']} | {cell(e['uniform'])} | "
            f"{cell(e['no_transfer'])} | {cell(e['transfer'])} | "
            f"{cell(e['transfer-no_transfer'])} | {cell(e['transfer-uniform'])} | "
            f"{cell(e['no_transfer-uniform'])} | "
            f"{e['transfer']['agree_ref']:.2f}/{e['no_transfer']['agree_ref']:.2f}/"
            f"{e['uniform']['agree_ref']:.2f} | "
            f"{max(e[a]['fit_seconds'] for a in ARMS):.2f} |"
        )


def cmd_fvi(args):
    for s in args.seeds:
        if 0 <= s <= 9:
            sys.exit("seeds 0-9 are reserved for the final report; use 100-109")
    jobs = [(args.experiment, s, args.samples, args.features) for s in args.seeds]
    t0 = time.perf_counter()
    if args.workers > 1:
        from concurrent.futures import ProcessPoolExecutor
        from multiprocessing import get_context

        with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
            results = list(pool.map(run_seed, jobs))
    else:
        results = [run_seed(j) for j in jobs]
    rows = [r for res in results for r in res]
    summary = summarize(rows)
    print_summary(summary)
    print(f"wall {time.perf_counter() - t0:.1f} s")
    _write(
        f"fvi_{args.experiment}_{args.tag}.json",
        {"args": vars(args), "rows": rows, "summary": summary},
    )


def cmd_summary(args):
    """Re-print the tables of earlier ``fvi`` runs from their JSON files."""
    rows = []
    for path in args.files:
        with open(path) as f:
            rows += json.load(f)["rows"]
    summary = summarize(rows)
    print_summary(summary)
    print()
    print(
        "| experiment | features | n | diverged unif/noTL/TL | backups unif/noTL/TL | "
        "fit s unif/noTL/TL | eval s | agree TL–noTL / TL–unif / noTL–unif |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for e in summary:
        print(
            f"| {e['experiment']} | {e['features']} | {e['samples']} | "
            + "/".join(str(e[a]["diverged"]) for a in ARMS)
            + " | "
            + "/".join(f"{e[a]['iterations']:.0f}" for a in ARMS)
            + " | "
            + "/".join(f"{e[a]['fit_seconds']:.2f}" for a in ARMS)
            + " | "
            + f"{np.mean([e[a]['eval_seconds'] for a in ARMS]):.2f} | "
            + f"{e['transfer-no_transfer']['action_agreement']:.2f} / "
            + f"{e['transfer-uniform']['action_agreement']:.2f} / "
            + f"{e['no_transfer-uniform']['action_agreement']:.2f} |"
        )
    if args.json:
        _write(args.json, {"files": args.files, "summary": summary})


def _write(name, obj):
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, name), "w") as f:
        json.dump(obj, f, indent=1, default=float)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("reference", "represent", "fvi", "project"):
        q = sub.add_parser(name)
        q.add_argument("--experiment", required=True, choices=sorted(GRIDS))
        q.add_argument(
            "--seeds",
            type=parse_seeds,
            default=parse_seeds("100-102"),
            help="evaluation / run seeds, e.g. 100-109 (0-9 are reserved)",
        )
        if name != "reference":
            q.add_argument("--features", nargs="+", required=True)
        if name == "represent":
            q.add_argument("--fit-samples", type=int, default=20000)
        if name in ("represent", "project"):
            q.add_argument(
                "--target",
                choices=("grid", "return"),
                default="grid",
                help="V* targets: the grid's values, or the return of its greedy policy",
            )
        if name in ("fvi", "project"):
            q.add_argument("--samples", type=int, nargs="+", default=[1000, 5000, 10000])
            q.add_argument("--workers", type=int, default=2)
        if name == "fvi":
            q.add_argument("--tag", default="run")
    q = sub.add_parser("summary")
    q.add_argument("files", nargs="+")
    q.add_argument("--json", default=None, help="file name under runs/feature_study/")
    args = p.parse_args(argv)
    {
        "reference": cmd_reference,
        "represent": cmd_represent,
        "fvi": cmd_fvi,
        "project": cmd_project,
        "summary": cmd_summary,
    }[args.cmd](args)


if __name__ == "__main__":
    main()
