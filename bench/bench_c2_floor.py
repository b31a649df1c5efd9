"""C2 in seconds at the measured floors of the chi + pi_tr build (issue 16's goal).

    python bench/bench_c2_floor.py [--seeds 10] [--repeats 3] [--rows SPEEDUP.json]

Runs ``cst-ros speedup`` on the paper's two experiments (or reads the rows of an earlier
run's ``--json``) and prints its RMST ratio in seconds, baseline / transfer with the 95 %
CI, three times: as measured; with every transfer (and guarded) row's chi + pi_tr
seconds scaled to the build's numpy floor; and scaled to its KD-tree floor.  The floors
are measured here, per experiment and seed, by builds that alternate within every
repeat (``bench_pi_tr.py`` defines them): the full build, the build whose LWRs keep only
their exact k = 16 queries and the least numpy work of any local linear fit (weights, one
gather, one batched product: "numpy floor"), and the build whose LWRs keep only the
queries ("kNN floor").  A seed's factor is the median over the repeats of floor / full.
If the CI's low end stays near 1 at the numpy floor, no faster build in numpy makes
transfer's gain in seconds certain: the rounds decide it (docs/results.md).  The factors
come from one process while the rows' seconds were measured in the speedup's workers;
only their ratios are used.
"""

import argparse
import contextlib
import copy
import io
import json
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from bench_pi_tr import _gram_only, _queries_only, build  # noqa: E402

from cst_ros import speedup  # noqa: E402
from cst_ros.core import experiment, lwr  # noqa: E402
from cst_ros.core.time_to_event import rmst_speedups  # noqa: E402

FLOORS = {"numpy floor": _gram_only, "kNN floor": _queries_only}


def speedup_rows(seeds):
    """The rows of ``cst-ros speedup --experiment all --seeds N`` (its JSON's rows)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "speedup.json")
        with contextlib.redirect_stdout(io.StringIO()):  # its report: the JSON has it all
            rc = speedup.main(["--seeds", str(seeds), "--json", path, "--quiet"])
        if rc != 0:
            raise SystemExit(f"cst-ros speedup exited with {rc}")
        with open(path) as f:
            return json.load(f)["rows"]


def floor_factors(experiment_name, seeds, n, repeats):
    """{floor name: {seed: median over repeats of floor build / full build seconds}}."""
    setup = experiment.Setup.load(experiment_name)
    full = lwr.LocallyWeightedRegression._predict_chunk
    out = {name: {} for name in FLOORS}
    for seed in seeds:
        src = experiment.learn_source_policy(setup, seed).policy_
        build(setup, src, n)  # warm-up
        ratios = {name: [] for name in FLOORS}
        for _ in range(repeats):
            t = time.perf_counter()
            build(setup, src, n)
            base = time.perf_counter() - t
            try:
                for name, chunk in FLOORS.items():
                    lwr.LocallyWeightedRegression._predict_chunk = chunk
                    t = time.perf_counter()
                    build(setup, src, n)
                    ratios[name].append((time.perf_counter() - t) / base)
            finally:
                lwr.LocallyWeightedRegression._predict_chunk = full
        for name in FLOORS:
            out[name][seed] = float(np.median(ratios[name]))
    return out


def scaled(rows, factors):
    """The rows with each transfer/guarded row's chi + pi_tr seconds times its factor
    (``factors[(experiment, seed)]``), everything that counts them shifted alike."""
    rows = copy.deepcopy(rows)
    for r in rows:
        if not experiment.transfer_overhead_seconds(r):  # an arm that does not build them
            continue
        cut = (1.0 - factors[(r["experiment"], r["seed"])]) * r["pi_tr_seconds"]
        for key in ("alg4_seconds_to_reference", "alg4_seconds_to_near_optimal"):
            if r.get(key) is not None:
                r[key] -= cut
        r["alg4_total_seconds"] -= cut
    return rows


def seconds_ratios(rows):
    """{(experiment, baseline): 'geomean [low, high] p'} of the RMST ratio in seconds."""
    return {
        (e["experiment"], e["baseline"]): (
            f"{e['geomean']:.2f}x [{e['ci95_low']:.2f}, {e['ci95_high']:.2f}] p={e['p_value']:.3f}"
        )
        for e in rmst_speedups(rows)
        if e["metric"] == "rmst_seconds"
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 (default 10)")
    parser.add_argument("--repeats", type=int, default=3, help="builds per seed (default 3)")
    parser.add_argument("--rows", metavar="SPEEDUP.json", help="rows of an earlier run")
    args = parser.parse_args(argv)
    if args.rows:
        with open(args.rows) as f:
            rows = json.load(f)["rows"]
    else:
        t = time.perf_counter()
        rows = speedup_rows(args.seeds)
        print(f"cst-ros speedup --seeds {args.seeds}: {time.perf_counter() - t:.1f} s")
    runs = sorted({(r["experiment"], r["seed"], r["samples"]) for r in rows})
    factors = {name: {} for name in FLOORS}
    for name in sorted({e for e, _, _ in runs}):
        seeds = sorted({s for e, s, _ in runs if e == name})
        (n,) = {m for e, _, m in runs if e == name}
        per_seed = floor_factors(name, seeds, n, args.repeats)
        for floor, by_seed in per_seed.items():
            factors[floor].update({(name, s): f for s, f in by_seed.items()})
            f = np.array(list(by_seed.values()))
            print(
                f"{name}: {floor} / full build, median {np.median(f):.2f} "
                f"(seeds {f.min():.2f}-{f.max():.2f}, {args.repeats} alternated repeats)"
            )
    columns = {"as measured": seconds_ratios(rows)}
    for floor in FLOORS:
        columns[f"at the {floor}"] = seconds_ratios(scaled(rows, factors[floor]))
    print("RMST ratio in seconds, baseline / transfer, 95 % CI, one-sided p")
    print(f"{'experiment':<18} | {'baseline':<11} | " + " | ".join(f"{c:<30}" for c in columns))
    for key in columns["as measured"]:
        cells = " | ".join(f"{col[key]:<30}" for col in columns.values())
        print(f"{key[0]:<18} | {key[1]:<11} | {cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
