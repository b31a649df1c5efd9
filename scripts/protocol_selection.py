"""Protocol selection for issue 7 on the held-out seeds 100-109 (never 0-9).

Runs candidate Algorithm 4 protocols (sample handling x stop rule) of both experiments at
the Table 1 sample counts and at the speed-up experiment's 7000 points, all three arms,
and prints per protocol: the mean A4 final reward over arms and counts (the
arm-neutral selection criterion of docs/protocol.md), the share of runs that stopped
before the cap, mean rounds, and per arm the A4 reward, the near-optimal rounds and the
paired speed-ups.  Usage:

    python scripts/protocol_selection.py [--experiment E] [--protocols P0,P1] [--json PATH]
"""

import argparse
import copy
import json
import sys
import time

import numpy as np

from cst_ros.core.config import EXPERIMENTS, load_parameters
from cst_ros.core.experiment import run_grid, speedups, summarize

PROTOCOLS = {
    "P0": {"sample_handling": "replace", "stop": "psi"},
    "P1": {
        "sample_handling": "replace",
        "stop": "policy_or_reward",
        "policy_tol": 0.02,
        "reward_tol": 0.1,
        "patience": 2,
    },
    "P2": {
        "sample_handling": "accumulate",
        "stop": "policy_or_reward",
        "policy_tol": 0.02,
        "reward_tol": 0.1,
        "patience": 2,
    },
    "P3": {"sample_handling": "accumulate", "stop": "psi"},
    "P4": {
        "sample_handling": "accumulate",
        "stop": "policy_or_reward",
        "policy_tol": 0.02,
        "reward_tol": 0.1,
        "patience": 3,
    },
    "P5": {
        "sample_handling": "replace",
        "stop": "policy_or_reward",
        "policy_tol": 0.02,
        "reward_tol": 0.1,
        "patience": 3,
    },
    # second round, after P2 was found to stop pi1* on the pendulum at a stable failure
    # (the reward test fires while nothing swings up): the policy test on changed
    # actions only
    "Q2": {"sample_handling": "accumulate", "stop": "policy", "policy_tol": 0.02, "patience": 2},
    "Q3": {"sample_handling": "accumulate", "stop": "policy", "policy_tol": 0.05, "patience": 2},
}
SEEDS = range(100, 110)
SOURCE_FIXED = True
COUNTS = (1000, 5000, 7000, 10000)


def params_for(experiment, protocol, cap):
    p = copy.deepcopy(load_parameters(experiment))
    p["fvi"].update(PROTOCOLS[protocol])
    if SOURCE_FIXED:  # third round: pi1* always from the protocol that solves the source
        p["source"].update(sample_handling="replace", stop="psi")
    else:
        p["source"].pop("sample_handling", None)
        p["source"].pop("stop", None)
    p["fvi"]["max_outer"] = cap
    p["fvi"].setdefault("policy_tol", 0.02)
    p["fvi"].setdefault("reward_tol", 0.1)
    return p


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", default="all")
    ap.add_argument("--protocols", default=",".join(PROTOCOLS))
    ap.add_argument("--cap", type=int, default=15, help="max_outer of every protocol")
    ap.add_argument("--counts", default=",".join(map(str, COUNTS)))
    ap.add_argument("--json")
    ap.add_argument(
        "--source-follows",
        action="store_true",
        help="pi1* with the candidate protocol too (the first two rounds)",
    )
    a = ap.parse_args(argv)
    global SOURCE_FIXED
    SOURCE_FIXED = not a.source_follows
    exps = EXPERIMENTS if a.experiment == "all" else (a.experiment,)
    counts = [int(c) for c in a.counts.split(",")]
    out = {}
    for exp in exps:
        for proto in a.protocols.split(","):
            import os
            import tempfile

            import yaml

            d = tempfile.mkdtemp()
            path = os.path.join(d, f"{exp}.yaml")
            with open(path, "w") as f:
                yaml.safe_dump({"/**": {"ros__parameters": params_for(exp, proto, a.cap)}}, f)
            t0 = time.perf_counter()
            rows = run_grid([path], SEEDS, counts, workers=2)
            wall = time.perf_counter() - t0
            for r in rows:
                r.pop("psi_fixed"), r.pop("psi_alg4")
            summ = summarize(rows)
            sp = speedups(rows)
            capped = np.mean([r["alg4_stop_reason"] == "max_outer" for r in rows])
            mean_a4 = np.mean([r["alg4_final_reward"] for r in rows])
            src = {r["seed"]: r["source_final_reward"] for r in rows}
            print(
                f"\n== {exp} {proto} {PROTOCOLS[proto]}: grid {wall:.1f} s; mean A4 reward "
                f"(all arms, counts) {mean_a4:.3f}; capped {capped:.0%}; mean rounds "
                f"{np.mean([r['alg4_iterations'] for r in rows]):.1f}; pi1* final reward per seed "
                f"{np.round(list(src.values()), 2).tolist()}",
                flush=True,
            )
            for e in sorted(summ, key=lambda e: (e["samples"], e["arm"])):
                a1, a4 = e["fixed_final_reward"], e["alg4_final_reward"]
                near = e["alg4_rounds_to_near_optimal"]["mean"] or float("nan")
                print(
                    f"  n={e['samples']:>5} {e['arm']:<11} A1 {a1['mean']:6.2f}"
                    f" A4 {a4['mean']:6.2f} ±{a4['ci95']:.2f}"
                    f" rounds {e['alg4_iterations']['mean']:5.1f} reached {e['reached']:>2}"
                    f" rounds-to-near {near:5.2f}"
                    f" stops {e['stop_reasons']}"
                )
            for s in sp:
                if s["geomean"] is not None:
                    print(
                        f"  speed-up n={s['samples']} vs {s['baseline']:<11} {s['metric']:<7} "
                        f"{s['geomean']:.2f} [{s['ci95_low'] or float('nan'):.2f}, "
                        f"{s['ci95_high'] or float('nan'):.2f}] both reached {s['both_reached']}"
                    )
            out[f"{exp}/{proto}"] = {
                "protocol": PROTOCOLS[proto],
                "wall": wall,
                "mean_a4": mean_a4,
                "capped": capped,
                "summary": summ,
                "speedups": sp,
            }
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
