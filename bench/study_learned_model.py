"""Study: the target task known only from data (a learned dynamics model, process noise).

For each experiment and seed, the target's dynamics are learned (``LearnedDynamics``)
from the n random target transitions chi is learned from (``chi_stream(seed, n,
"target")``: what the simulator node publishes and a bag records).  Algorithm 4's
``transfer`` (pi_tr prior) and ``no_transfer`` (random prior) arms then plan either on
the true target (``model=None``) or on the learned one (``model=LearnedSystem``); every
policy is evaluated on the true target.  The reward function is the known task's.

Parts (each row: mean +- 95% CI half-width over the seeds):

1. noise 0, n = ``--samples`` (5000): Algorithm 4 final rewards per arm and model, the
   paired transfer gain, the model's one-step RMSE per state variable on 2000 held-out
   transitions (stream stage 1000, used by this study only).
2. process noise ``--noise`` (fraction of the state box per control step, target only),
   n = ``--noisy-samples`` (1000): the same arms and the paired transfer gain; for
   comparison the same at noise 0.
``--select`` instead runs part 2 for a list of noise fractions on held-out seeds 100-102
(how the noise level was chosen).

Run single-process: ``OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 python
bench/study_learned_model.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from cst_ros.core.dynamics_model import LearnedDynamics, LearnedSystem
from cst_ros.core.evaluation import confidence_interval
from cst_ros.core.experiment import (
    Setup,
    chi_stream,
    learn_chi,
    learn_pi_tr,
    learn_source_policy,
    random_prior,
    run_arm,
    stream,
)
from cst_ros.core.tasks import make_system

HELD_OUT_STAGE = 1000  # this study's held-out transitions (not a stage of the library)
HELD_OUT = 2000
ARMS = ("transfer", "no_transfer")


def with_noise(setup: Setup, fraction: float) -> Setup:
    """``setup`` with target process noise = ``fraction`` of the state box per step."""
    if fraction == 0:
        return setup
    noise = fraction * (setup.target.state_high - setup.target.state_low)
    params = {**setup.config.target.system, "process_noise": tuple(noise.tolist())}
    return dataclasses.replace(setup, target=make_system(**params))


def run_cell(setup: Setup, src, seed: int, n: int) -> list[dict]:
    """The four runs (arm x model) of one seed and sample count, plus model diagnostics."""
    t0 = time.perf_counter()
    chi = learn_chi(setup, n, seed)
    pi_tr = learn_pi_tr(setup, chi, src.policy_, n, seed)
    S, A, S_next = setup.target.sample_transitions(chi_stream(seed, n, "target"), n)
    dyn = LearnedDynamics.for_system(setup.target).fit(S, A, S_next)
    St, At, St_next = setup.target.sample_transitions(stream(seed, n, HELD_OUT_STAGE), HELD_OUT)
    rmse = dyn.one_step_error(St, At, St_next)
    # the model's error against the mean model (the noise-free part of the error)
    rmse_mean = np.sqrt(
        np.mean(
            setup.target.space().difference(dyn.predict(St, At), setup.target.step(St, At)) ** 2,
            axis=0,
        )
    )
    learned = LearnedSystem(setup.target, dyn)
    eval_starts = setup.evaluation_starts(seed)
    rows = []
    for arm in ARMS:
        for name, model in (("true", None), ("learned", learned)):
            prior = pi_tr if arm == "transfer" else random_prior(setup, n, seed)
            t1 = time.perf_counter()
            r = run_arm(setup, prior, n, seed, eval_starts, model=model)
            rows.append(
                {
                    "seed": seed,
                    "samples": n,
                    "arm": arm,
                    "model": name,
                    "alg4_final_reward": r["alg4_final_reward"],
                    "fixed_final_reward": r["fixed_final_reward"],
                    "alg4_iterations": r["alg4_iterations"],
                    "alg4_stop_reason": r["alg4_stop_reason"],
                    "seconds": time.perf_counter() - t1,
                    "rmse": rmse.tolist(),
                    "rmse_vs_mean": rmse_mean.tolist(),
                }
            )
    print(f"  seed {seed} n {n}: {time.perf_counter() - t0:.1f} s", flush=True)
    return rows


def run_part(name: str, seeds, n: int, noise: float) -> list[dict]:
    setup = with_noise(Setup.load(name), noise)
    rows = []
    for seed in seeds:
        src = learn_source_policy(setup, seed)
        for r in run_cell(setup, src, seed, n):
            rows.append({"experiment": name, "noise": noise, **r})
    return rows


def ci(values) -> str:
    m, h = confidence_interval(values)
    return f"{m:+.3f} ± {h:.3f}"


def table(rows: list[dict], metric: str = "alg4_final_reward") -> str:
    """Markdown: per model, each arm's metric and the paired transfer - no_transfer."""
    out = ["| model | transfer | no_transfer | gain (paired) | seeds |", "|---|---|---|---|---|"]
    for model in ("true", "learned"):
        by = {(r["arm"], r["seed"]): r[metric] for r in rows if r["model"] == model}
        seeds = sorted({s for _, s in by})
        tr = [by[("transfer", s)] for s in seeds]
        nt = [by[("no_transfer", s)] for s in seeds]
        gain = [a - b for a, b in zip(tr, nt, strict=True)]
        out.append(f"| {model} | {ci(tr)} | {ci(nt)} | {ci(gain)} | {len(seeds)} |")
    # learned - true, paired, per arm
    for arm in ARMS:
        by = {(r["model"], r["seed"]): r[metric] for r in rows if r["arm"] == arm}
        seeds = sorted({s for _, s in by})
        d = [by[("learned", s)] - by[("true", s)] for s in seeds]
        out.append(f"| learned - true ({arm}) | {ci(d)} | | | {len(seeds)} |")
    return "\n".join(out)


def rmse_table(rows: list[dict], state_names) -> str:
    first = {r["seed"]: r for r in rows}
    out = [
        "| variable | one-step RMSE (vs noisy s') | RMSE vs mean model |",
        "|---|---|---|",
    ]
    for i, v in enumerate(state_names):
        a = [r["rmse"][i] for r in first.values()]
        b = [r["rmse_vs_mean"][i] for r in first.values()]
        out.append(f"| {v} | {np.mean(a):.2e} (max {np.max(a):.2e}) | {np.mean(b):.2e} |")
    return "\n".join(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--experiments", nargs="+", default=["mass_spring"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--samples", type=int, default=5000)
    p.add_argument("--noisy-samples", type=int, default=1000)
    p.add_argument("--noise", type=float, default=0.0025)
    p.add_argument("--select", type=float, nargs="*", default=None)
    p.add_argument("--parts", default="12")
    p.add_argument("--out", default="")
    a = p.parse_args()
    results = {}
    for name in a.experiments:
        names = Setup.load(name).target.state_names
        if a.select is not None:
            for frac in a.select:
                rows = run_part(name, range(100, 103), a.noisy_samples, frac)
                results[f"{name}/select/{frac}"] = rows
                print(
                    f"\n### {name}, selection seeds 100-102, n={a.noisy_samples}, "
                    f"noise {frac:g} of the box\n{table(rows)}\n{rmse_table(rows, names)}"
                )
            continue
        seeds = range(a.seeds)
        if "1" in a.parts:
            rows = run_part(name, seeds, a.samples, 0.0)
            results[f"{name}/noise0/{a.samples}"] = rows
            print(
                f"\n### {name}, noise 0, n={a.samples}\n{table(rows)}\n{rmse_table(rows, names)}"
            )
        if "2" in a.parts:
            for frac in (a.noise, 0.0):
                rows = run_part(name, seeds, a.noisy_samples, frac)
                results[f"{name}/noise{frac}/{a.noisy_samples}"] = rows
                print(
                    f"\n### {name}, noise {frac:g} of the box, n={a.noisy_samples}\n"
                    f"{table(rows)}\n{rmse_table(rows, names)}"
                )
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(results, fh, indent=1)


if __name__ == "__main__":
    main()
