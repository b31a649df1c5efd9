"""The negative-transfer guard on seeds 0-9 (issue: "Beyond the paper", part 2).

For each experiment, with the paper's common subspace and with a deliberately wrong one,
Algorithm 4 at n = 1000 in the arms transfer, no_transfer and guarded: how often the guard
accepts pi_tr, and the paired differences of the final-state reward (mean +- 95% CI).

    python bench/study_guard.py [--seeds 10] [--first-seed 0] [--samples 1000] [--json PATH]

The guard's threshold (0) and roll-out budget (200 starts x 50 steps) were chosen before
this study; held-out seeds 100-109 were used only to look at the score's distribution.
"""

import argparse
import json
import sys
import time

from cst_ros.core.config import ExperimentConfig
from cst_ros.core.experiment import paired_differences, run_grid

SETTINGS = (
    ("mass_spring", "paper", ["x1", "v1"], ["x1", "v1"]),
    ("mass_spring", "wrong x1<->v1", ["x1"], ["v1"]),
    ("pendulum_cartpole", "paper", ["theta", "omega"], ["theta", "omega"]),
    ("pendulum_cartpole", "wrong omega<->xdot", ["omega"], ["xdot"]),
)
ARMS = ("transfer", "no_transfer", "guarded")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--workers", type=int, default=0)
    p.add_argument("--json", metavar="PATH")
    args = p.parse_args(argv)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    out = []
    for exp, label, s1, s2 in SETTINGS:
        cfg = ExperimentConfig.from_yaml(exp).with_values(
            {"source.subspace": s1, "target.subspace": s2}
        )
        t0 = time.perf_counter()
        rows = [
            r
            for r in run_grid([cfg], seeds, [args.samples], workers=args.workers or None)
            if r["arm"] in ARMS
        ]
        guarded = [r for r in rows if r["arm"] == "guarded"]
        accepted = sum(r["guard_accepted"] for r in guarded)
        diffs = paired_differences(
            rows, "transfer", ("no_transfer",), ("alg4_final_reward",)
        ) + paired_differences(
            rows, "guarded", ("no_transfer", "transfer"), ("alg4_final_reward",)
        )
        scores = [round(r["guard_score"], 4) for r in guarded]
        print(
            f"{exp:<18} {label:<20} guard accepted {accepted}/{len(guarded)}  scores {scores}"
            f"  ({time.perf_counter() - t0:.0f} s)"
        )
        for d in diffs:
            print(
                f"    A4 final reward {d['arm']:<8} - {d['baseline']:<11} "
                f"{d['mean']:+.2f} ± {d['ci95']:.2f}  ({d['seeds']} seeds)"
            )
        sys.stdout.flush()
        out.append(
            {
                "experiment": exp,
                "subspace": label,
                "source_subspace": s1,
                "target_subspace": s2,
                "accepted": accepted,
                "seeds": len(guarded),
                "scores": scores,
                "paired": diffs,
                "rows": [
                    {k: r[k] for k in ("seed", "arm", "alg4_final_reward", "fixed_final_reward")}
                    for r in rows
                ],
            }
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
