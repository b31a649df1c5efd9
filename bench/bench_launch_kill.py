"""kill -9 (or SIGSTOP) of one process during `cst-ros launch`, each in turn.

For each process: start a recorded launch, wait until the run is under way (the source
FVI's first outer iteration is in the output), SIGKILL that process, and measure what the
launch does: exit code, seconds from the kill to the launch's exit, its last error line,
whether any process of the run is left, and whether the bag can be read (a recorder
killed with -9 leaves a cut file: the launch recovers it next to the original).

    python bench/bench_launch_kill.py                      # all 8 processes, mass_spring
    python bench/bench_launch_kill.py --only mapper bag_recorder
    python bench/bench_launch_kill.py --signal STOP         # frozen, not dead: named
"""

import argparse
import os
import signal
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "test"))

from common_helpers import kill_run  # noqa: E402  (test_launch.py uses it too)

from cst_ros.launch.graph import GRAPH, RECORDER  # noqa: E402  (standard library only)

PROCESSES = [name for name, *_ in GRAPH] + [RECORDER]


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--only", nargs="+", choices=PROCESSES, default=PROCESSES)
    p.add_argument("--experiment", default="mass_spring")
    p.add_argument("--dir", help="where runs/ goes (default: a temporary directory)")
    p.add_argument(
        "--signal",
        choices=("KILL", "STOP"),
        default="KILL",
        help="SIGKILL (dead) or SIGSTOP (frozen: named within 10 s) (default KILL)",
    )
    a = p.parse_args(argv)
    sig = getattr(signal, f"SIG{a.signal}")
    workdir = a.dir or tempfile.mkdtemp(prefix="cst_kill_")
    os.makedirs(workdir, exist_ok=True)
    print(f"SIG{a.signal} during `cst-ros launch {a.experiment}`, in {workdir}")
    print(
        f"{'killed':<18} {'rc':>3} {'s to exit':>9} {'left':>5} {'tracebacks':>10}  bag; "
        f"error line"
    )
    bad = 0
    for victim in a.only:
        r = kill_run(victim, workdir, a.experiment, sig=sig)
        clean = r["killed"] and not r["left"] and not r["tracebacks"]
        clean = clean and not r["bag"].startswith("unreadable")
        if a.signal == "KILL":
            ok = clean and r["rc"] == 1 and r["seconds"] < 10 and len(r["errors"]) == 1
        else:
            # frozen: named within 10 s, or its part was done and the run ended without it
            # (rc 0), or a frozen recorder's lost messages fail the bag check (one line)
            named = bool(r["errors"]) and r["errors"][0].startswith(
                f"cst-ros launch: error: {victim} (pid"
            )
            ok = clean and (
                (r["rc"] == 0 and not r["errors"])
                or (r["rc"] == 1 and len(r["errors"]) == 1 and not named)
                or (r["rc"] == 1 and len(r["errors"]) == 1 and r["named_seconds"] < 10)
            )
        bad += not ok
        secs = "-" if r["seconds"] is None else f"{r['seconds']:.1f}"
        print(
            f"{victim:<18} {r['rc']!s:>3} {secs:>9} {len(r['left']):>5} {r['tracebacks']:>10}  "
            f"{r['bag']}{' (recovered)' if r['recovered'] else ''}; "
            f"{r['errors'][0] if r['errors'] else '(no error line)'}"
            + ("" if ok else "   <-- FAILED"),
            flush=True,
        )
        if not ok:
            print("    " + "\n    ".join(r["output"].splitlines()[-12:]))
    print(
        f"\n{len(a.only) - bad}/{len(a.only)} "
        + (
            "kills ended with rc 1, one error line, < 10 s, nothing left, the bag readable"
            if a.signal == "KILL"
            else "stops ended cleanly: the process named within 10 s (or not needed any more: "
            "rc 0), one error line, nothing left, the bag readable"
        )
    )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
