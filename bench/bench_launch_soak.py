"""Soak: N consecutive default `cst-ros launch` runs of each experiment, every bag checked.

Per run it prints what it measured: exit code, wall time, the recorder's lost-message
count (its cst_ros_recorder metadata record), request count == reply count on every RPC
topic of the bag, the topics whose recorded count differs from what the publishers
reported sent (/cst_ros/sent), and the number of tracebacks in the launch's output
(every node's output is echoed there). Not part of `make test` (about 20 s a run).

    python bench/bench_launch_soak.py                  # 10 of each experiment = 20 runs
    python bench/bench_launch_soak.py --runs 2 --experiments mass_spring
"""

import argparse
import os
import re
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from cst_ros.bag.counts import check  # noqa: E402
from cst_ros.ros.supervisor import Supervisor  # noqa: E402


def one_run(experiment, name, workdir, extra):
    t0 = time.perf_counter()
    with Supervisor(output=open(os.devnull, "w")) as sup:  # the one supervisor
        # --verbose: every node line in the output, where the tracebacks are counted
        cmd = [sys.executable, "-m", "cst_ros.cli", "launch", experiment, "--name", name]
        cmd.append("--verbose")
        rc, out = sup.run_to_end("launch", [*cmd, *extra], cwd=workdir)
    wall = time.perf_counter() - t0
    row = {
        "experiment": experiment,
        "rc": rc,
        "wall": wall,
        "tracebacks": len(re.findall(r"^.*Traceback \(most recent call last\)", out, re.M)),
        "out": out,
    }
    bag = os.path.join(workdir, "runs", name, f"{name}.mcap")
    if os.path.exists(bag):
        result = check(bag)
        row.update(
            lost=result["lost"],
            problems=result["problems"],
            rpc_unequal={t: rr for t, rr in result["rpc"].items() if rr[0] != rr[1]},
            rpc=result["rpc"],
            mismatched=result["missing"] + result["extra"],
            checked=sum(1 for t in result["topics"].values() if not t["early"]),
            sent=sum(t["sent"] for t in result["topics"].values()),
            recorded=sum(t["recorded"] for t in result["topics"].values()),
        )
    else:
        row.update(
            lost=None,
            problems=["no bag"],
            rpc_unequal={},
            rpc={},
            mismatched=[],
            checked=0,
            sent=0,
            recorded=0,
        )
    return row


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs", type=int, default=10, help="runs per experiment (default 10)")
    p.add_argument("--experiments", nargs="+", default=["mass_spring", "pendulum_cartpole"])
    p.add_argument("--dir", help="where the runs/ directory goes (default: a temporary one)")
    a, extra = p.parse_known_args(argv)
    workdir = a.dir or tempfile.mkdtemp(prefix="cst_soak_")
    os.makedirs(workdir, exist_ok=True)
    print(f"soak: {a.runs} run(s) of {', '.join(a.experiments)} in {workdir}", flush=True)
    print(
        f"{'#':>3} {'experiment':<18} {'rc':>3} {'wall s':>7} {'lost':>5} {'sent':>6} "
        f"{'in bag':>6} {'topics ok':>9} {'rpc req==rep':>12} {'tracebacks':>10}  problems"
    )
    rows = []
    stamp = time.strftime("%H%M%S")
    for i in range(a.runs):
        for experiment in a.experiments:
            row = one_run(experiment, f"soak_{stamp}_{experiment}_{i}", workdir, extra)
            rows.append(row)
            rpc_ok = f"{len(row['rpc']) - len(row['rpc_unequal'])}/{len(row['rpc'])}"
            print(
                f"{len(rows):>3} {experiment:<18} {row['rc']:>3} {row['wall']:>7.1f} "
                f"{'?' if row['lost'] is None else row['lost']:>5} {row['sent']:>6} "
                f"{row['recorded']:>6} {row['checked'] - len(row['mismatched']):>4}/"
                f"{row['checked']:<4} {rpc_ok:>12} {row['tracebacks']:>10}  "
                f"{'; '.join(row['problems'])[:200] or '-'}"
                + (f"  rpc {row['rpc_unequal']}" if row["rpc_unequal"] else ""),
                flush=True,
            )
            if row["rc"] != 0 or row["tracebacks"]:
                tail = "\n".join(row["out"].splitlines()[-15:])
                print(f"    --- last lines of run {len(rows)} ---\n{tail}", flush=True)
    bad = [
        r
        for r in rows
        if r["rc"] != 0 or r["lost"] != 0 or r["problems"] or r["rpc_unequal"] or r["tracebacks"]
    ]
    walls = sorted(r["wall"] for r in rows)
    print(
        f"\n{len(rows)} runs: {len(rows) - len(bad)} clean; messages lost in total "
        f"{sum(r['lost'] or 0 for r in rows)} (unknown in "
        f"{sum(r['lost'] is None for r in rows)}); runs with rpc requests != replies "
        f"{sum(bool(r['rpc_unequal']) for r in rows)}; runs with sent != recorded "
        f"{sum(bool(r['mismatched']) for r in rows)}; runs with tracebacks "
        f"{sum(bool(r['tracebacks']) for r in rows)}; rc != 0 {sum(r['rc'] != 0 for r in rows)}; "
        f"wall {walls[0]:.1f}-{walls[-1]:.1f} s (median {walls[len(walls) // 2]:.1f})"
    )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
