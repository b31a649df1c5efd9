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
import contextlib
import os
import re
import signal
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from cst_ros.launch import GRAPH  # noqa: E402  (standard library + PyYAML only)
from cst_ros.ros.supervisor import LineBuffer, Supervisor, process_alive  # noqa: E402

PROCESSES = [name for name, *_ in GRAPH] + ["bag_recorder"]
_STARTED = re.compile(r"^\[(\w+)\] started pid (\d+)")
_UNDER_WAY = re.compile(r"^\[source_fvi\] .*outer iteration 1:")


def kill_run(
    victim, workdir, experiment="mass_spring", samples=None, timeout=120.0, sig=signal.SIGKILL
):
    """One launch with ``victim`` sent ``sig`` (SIGKILL; SIGSTOP: frozen) once the run is
    under way; a dict of figures."""
    from cst_ros.bag.counts import check
    from cst_ros.bag.reader import BagError

    name = f"kill_{victim}_{time.strftime('%H%M%S')}"
    cmd = [sys.executable, "-m", "cst_ros.cli", "launch", experiment, "--name", name]
    if samples:
        cmd += ["--samples", str(samples)]
    pids, lines, killed_at, named_at = {}, [], None, []
    under_way = threading.Event()

    def on_line(line):
        lines.append(line + "\n")
        if line.startswith("cst-ros launch: error:") and not named_at:
            named_at.append(time.monotonic())
        m = _STARTED.match(line)
        if m:
            pids[m.group(1)] = int(m.group(2))
        if _UNDER_WAY.match(line):
            under_way.set()

    # the launch under the one supervisor: its own process group, stopped with SIGINT,
    # SIGTERM, SIGKILL if it outlives the wait; the supervisor's ROS_DOMAIN_ID is a free one
    with Supervisor(output=open(os.devnull, "w")) as sup:
        proc = sup.start("launch", cmd, cwd=workdir, output=LineBuffer(on_line))
        if under_way.wait(timeout) and victim in pids and proc.poll() is None:
            os.kill(pids[victim], sig)
            killed_at = time.monotonic()
        with contextlib.suppress(TimeoutError):  # rc None: the launch did not end
            sup.wait_until(lambda: proc.poll() is not None, timeout=timeout)
        ended_at = time.monotonic()
        rc = proc.poll()
    errors = [ln.rstrip() for ln in lines if ln.startswith("cst-ros launch: error:")]
    left = {n: p for n, p in pids.items() if process_alive(p)}
    bag = os.path.join(workdir, "runs", name, f"{name}.mcap")
    recovered = bag[: -len(".mcap")] + ".recovered.mcap"
    readable = None
    try:
        result = check(recovered if os.path.exists(recovered) else bag)
        readable = f"{sum(result['counts'].values())} messages"
    except (BagError, OSError) as exc:
        readable = f"unreadable: {exc}"
    return {
        "victim": victim,
        "killed": killed_at is not None,
        "rc": rc,
        "seconds": None if killed_at is None else ended_at - killed_at,
        # from the signal to the error line that names the process
        "named_seconds": None if killed_at is None or not named_at else named_at[0] - killed_at,
        "errors": errors,
        "left": left,
        "bag": readable,
        "recovered": os.path.exists(recovered),
        "tracebacks": sum("Traceback (most recent call last)" in ln for ln in lines),
        "output": "".join(lines),
    }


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
