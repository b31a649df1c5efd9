"""Ctrl-C of a real `ros2 launch cst_ros cst_ros.launch.py`: is every process gone in time?

The package is built into a wheel and installed into a scratch prefix, as the `installed`
fixture of test/test_ros2_launch.py does (the work tree's tracked files; run from a
`git archive` snapshot, the snapshot's files). Then, N times: `ros2 launch` of the graph in
a process group of its own, in a free ROS_DOMAIN_ID with LOCALHOST discovery; once the
three target results are latched (seen by a probe node: an event, no fixed sleep), every
descendant of the launch is listed through /proc, the group gets SIGINT (a terminal's
Ctrl-C), and each process's time to exit is measured (pidfds, from the SIGINT).

A run passes when every process is gone within the launch's SIGINT grace (ros2 launch's
default ``sigterm_timeout``, read from launch/actions/execute_local.py in the ros2cli venv:
5 s in launch 3.4), the launch itself handled the Ctrl-C and exited with its code (0).
Noted, not failed: the launch escalating, a node's shutdown watchdog or hard limit
(cst_ros.ros.runner), a node's non-zero exit code, tracebacks.

With --py-spy (and --native, --gdb), the thread states and stacks of a process still alive
--dump-at seconds after the SIGINT are printed, before the launch escalates to SIGTERM.

    CST_ROS2CLI_VENV=$PWD/.ros2cli .venv/bin/python bench/bench_ros2_launch_stop.py
    .venv/bin/python bench/bench_ros2_launch_stop.py --runs 5 --py-spy /path/to/py-spy --gdb
"""

import argparse
import json
import os
import re
import select
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "test"))

from cst_ros.launch.graph import GRAPH  # noqa: E402
from cst_ros.ros.supervisor import (  # noqa: E402
    LineBuffer,
    Supervisor,
    pick_domain_id,
    process_alive,
)

try:  # the test helpers need PyYAML and the package; a copy of the one used if they fail
    from common_helpers import pip_install_prefix  # noqa: E402
except ImportError:  # pragma: no cover - a trimmed checkout

    def pip_install_prefix(source, prefix, cwd):
        return subprocess.run(
            [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--ignore-installed"]
            + ["--prefix", str(prefix), str(source)],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=cwd,
        )


RESULTS = (
    "/target/fvi_transfer/result",
    "/target/fvi_no_transfer/result",
    "/target/fvi_uniform/result",
)
# (namespace, node name) -> the graph's process name
_NAMES = {(ns.rstrip("/") or "/", node): proc for proc, _, ns, node, _ in GRAPH}
_DEFAULT_GRACE_S = 5.0  # launch 3.4.3 ExecuteLocal: LaunchConfiguration('sigterm_timeout', 5)


def launch_sigint_grace(venv):
    """(seconds, where read) of ros2 launch's default ``sigterm_timeout`` in ``venv``."""
    for path in Path(venv).glob("lib/python3*/site-packages/launch/actions/execute_local.py"):
        m = re.search(r"'sigterm_timeout', default=([0-9.]+)", path.read_text())
        if m:
            return float(m.group(1)), str(path)
    return _DEFAULT_GRACE_S, "not found in the sources: launch 3.4's default"


def source_files():
    """The files to build from: git's tracked files of the work tree (their working
    versions), or every file when ROOT is no git checkout (a `git archive` snapshot)."""
    git = subprocess.run(["git", "-C", ROOT, "ls-files", "-z"], capture_output=True)
    if git.returncode == 0 and os.path.isdir(os.path.join(ROOT, ".git")):
        return [f for f in git.stdout.decode().split("\0") if f]
    skip = {".git", ".venv", ".ros2cli", "build", "runs", "__pycache__"}
    out = []
    for top, dirs, names in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in skip and not d.endswith(".egg-info")]
        out += [os.path.relpath(os.path.join(top, n), ROOT) for n in names]
    return out


def install(venv, work):
    """Build the work tree's tracked files into a wheel (ros2cli's pip) and install it
    into ``work/prefix`` with this Python's pip (the nodes then run this venv)."""
    src = work / "src"
    for rel in source_files():
        if os.path.isfile(os.path.join(ROOT, rel)):
            os.makedirs(os.path.dirname(src / rel), exist_ok=True)
            shutil.copy2(os.path.join(ROOT, rel), src / rel)
    subprocess.run(
        [os.path.join(venv, "bin", "pip"), "wheel", "-q", "--no-deps", "--no-build-isolation"]
        + ["-w", str(work / "wheel"), str(src)],
        check=True,
        cwd=work,
    )
    wheel = next((work / "wheel").glob("cst_ros-*.whl"))
    done = pip_install_prefix(wheel, work / "prefix", work)
    if done.returncode != 0:
        raise SystemExit(f"installing {wheel.name} failed:\n{done.stderr}")
    return work / "prefix"


class Results:
    """The latched target results of one domain, seen from this process."""

    def __init__(self, domain_id):
        from std_msgs.msg import String

        from cst_ros.ros.background import BackgroundNode
        from cst_ros.ros.messages import latched_qos

        self.background = BackgroundNode("_bench_ros2_launch_stop_probe", domain_id=domain_id)
        self.results = {}
        self.done = threading.Event()
        for topic in RESULTS:
            self.background.node.create_subscription(
                String, topic, lambda m, t=topic: self._on(t, m), latched_qos()
            )

    def _on(self, topic, msg):
        self.results[topic] = json.loads(msg.data)
        if all(t in self.results for t in RESULTS):
            self.done.set()

    def close(self):
        self.background.close()


def descendants(pid):
    """The descendants of ``pid`` (not ``pid`` itself), from /proc."""
    from common_helpers import _family_tree

    return sorted(_family_tree(pid) - {pid})


def process_name(pid):
    """The graph's name of node process ``pid`` (its ``__ns``/``__node`` remaps), else
    its command name."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return f"pid {pid}"
    remaps = dict(a.split(":=", 1) for a in argv if a.startswith(("__ns:=", "__node:=")))
    if "__node" in remaps:
        return _NAMES.get((remaps.get("__ns", "/"), remaps["__node"]), remaps["__node"])
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return f"pid {pid}"


def dump_stacks(pid, name, a, into):
    """The Python stacks (py-spy) and, with ``a.gdb``, the native stacks of every thread
    of ``pid``, appended to ``into`` as one text."""
    parts = [thread_states(pid)]
    for cmd in (
        [a.py_spy, "dump", "--pid", str(pid)] + (["--native"] if a.native else []),
        ["gdb", "-p", str(pid), "-batch", "-ex", "thread apply all bt"] if a.gdb else None,
    ):
        if cmd is None:
            continue
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
            parts.append((r.stdout + r.stderr).rstrip())
        except (OSError, subprocess.TimeoutExpired) as exc:
            parts.append(f"{cmd[0]} failed: {exc}")
    into.append(f"--- {name} (pid {pid}) ---\n" + "\n".join(parts))


def thread_states(pid, interval=0.5):
    """One line per thread of ``pid``: name, state, kernel wait channel and the CPU share
    it used over ``interval`` s (a spinning thread shows ~100%)."""

    def sample():
        out = {}
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
                wchan = Path(f"/proc/{pid}/task/{tid}/wchan").read_text()
            except OSError:
                continue
            name = stat[stat.index("(") + 1 : stat.rindex(")")]
            fields = stat[stat.rindex(")") + 2 :].split()
            out[tid] = (name, fields[0], wchan or "-", int(fields[11]) + int(fields[12]))
        return out

    try:
        first = sample()
        time.sleep(interval)
        second = sample()
    except OSError as exc:
        return f"/proc/{pid}: {exc}"
    hz = os.sysconf("SC_CLK_TCK")
    lines = [f"threads of {pid} (state, wchan, CPU over {interval:g} s):"]
    for tid, (name, state, wchan, ticks) in sorted(second.items()):
        cpu = 100.0 * (ticks - first.get(tid, (0, 0, 0, ticks))[3]) / hz / interval
        lines.append(f"  {tid:>7} {name:<16} {state} {wchan:<24} {cpu:5.0f}%")
    return "\n".join(lines)


def watch_exits(pids, t0, until, on_tick=None):
    """{pid: seconds from ``t0`` to its exit} of ``pids`` (pidfds), waiting until ``until``
    (monotonic); ``on_tick(now)`` is called between waits (at most 0.1 s apart)."""
    fds = {}
    gone = {}
    for pid in pids:
        try:
            fds[os.pidfd_open(pid)] = pid
        except ProcessLookupError:
            gone[pid] = 0.0  # exited before the SIGINT
    try:
        while fds and (remaining := until - time.monotonic()) > 0:
            ready, _, _ = select.select(list(fds), [], [], min(0.1, remaining))
            now = time.monotonic()
            for fd in ready:
                gone[fds.pop(fd)] = now - t0
                os.close(fd)
            if on_tick is not None:
                on_tick(now)
    finally:
        for fd in fds:
            os.close(fd)
    return gone


def one_run(i, venv, prefix, work, a, grace):
    """One launch, its results, the SIGINT and the exits; a dict of figures."""
    domain = pick_domain_id()
    scratch = work / f"run{i:02d}"
    scratch.mkdir()
    site = prefix / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    script = (
        f". {venv}/env.sh && export ROS_DOMAIN_ID={domain} "
        f"ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_HOME={scratch} "
        f"ROS_LOG_DIR={scratch}/log TMPDIR={scratch} && "
        f"exec ros2 launch cst_ros cst_ros.launch.py experiment:={a.experiment} "
        f"samples:={a.samples} run_id:=stop-{i}"
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith(("ROS_", "AMENT_"))}
    env.update(AMENT_PREFIX_PATH=str(prefix), PYTHONPATH=str(site), PYTHONUNBUFFERED="1")
    row = {"run": i, "domain": domain, "rc": None, "gone": {}, "names": {}, "dumps": []}
    lines = LineBuffer()
    probe = Results(domain)
    sup = Supervisor(
        env=env, domain_id=domain, discovery_range="LOCALHOST", output=lines, sigint_timeout=30
    )
    try:
        launch = sup.start("ros2_launch", ["bash", "-c", script])
        t_start = time.monotonic()
        try:
            sup.wait_until(probe.done.is_set, timeout=a.timeout, what="the three results")
        except Exception as exc:  # noqa: BLE001 - ended or timed out: the run fails
            row["error"] = str(exc)
            return row
        row["to_results"] = time.monotonic() - t_start
        pids = descendants(launch.pid)
        row["names"] = {p: process_name(p) for p in pids}
        dumped = set()
        dumpers = []

        def on_tick(now):
            if not a.py_spy or now - t0 < a.dump_at:
                return
            for p in pids:
                if p not in dumped and process_alive(p):
                    dumped.add(p)
                    t = threading.Thread(
                        target=dump_stacks, args=(p, row["names"][p], a, row["dumps"])
                    )
                    t.start()
                    dumpers.append(t)

        os.killpg(launch.pid, signal.SIGINT)  # the terminal's Ctrl-C: the whole group
        t0 = time.monotonic()
        row["gone"] = watch_exits(pids + [launch.pid], t0, t0 + a.wait, on_tick)
        for t in dumpers:
            t.join()
        row["launch_s"] = row["gone"].pop(launch.pid, None)
        row["left"] = [p for p in pids if p not in row["gone"] and process_alive(p)]
    finally:
        probe.close()
        row["rc"] = sup.stop()["ros2_launch"]  # SIGINT again, SIGTERM, SIGKILL if still there
        sup.close()
        row["out"] = lines.text()
        (scratch / "launch.log").write_text(row["out"])  # kept with --dir
    out = row["out"]
    row["ctrl_c"] = "user interrupted with ctrl-c" in out  # launch's own SIGINT handler ran
    row["notes"] = [
        what
        for what, n in (
            ("launch escalated to SIGTERM", out.count("escalating to 'SIGTERM'")),
            ("shutdown watchdog (exit 0)", out.count("shutdown did not finish within")),
            ("hard limit (stacks, exit 1)", len(re.findall(r"Timeout \(\d+:\d+:[\d.]+\)!", out))),
            ("a node exited non-zero", len(re.findall(r"process has died", out))),
            ("tracebacks", out.count("Traceback (most recent call last)")),
        )
        if n
    ]
    return row


def verdict(row, grace):
    """Why the run failed ('' if it passed): a process left or gone after the grace, the
    launch's rc not a Ctrl-C's (0), or the SIGINT not seen by the launch itself."""
    if "error" in row:
        return row["error"]
    why = []
    late = {row["names"][p]: s for p, s in row["gone"].items() if s > grace}
    if row["left"]:
        why.append("left running: " + ", ".join(row["names"][p] for p in row["left"]))
    if late:
        why.append("after the grace: " + ", ".join(f"{n} {s:.1f} s" for n, s in late.items()))
    if len(row["names"]) < len(GRAPH):
        why.append(f"{len(row['names'])} processes under the launch, not {len(GRAPH)}")
    if row["launch_s"] is None:
        why.append("the launch did not exit")
    if row["rc"] != 0:
        why.append(f"launch rc {row['rc']}")
    if not row["ctrl_c"]:
        why.append("the launch did not handle the SIGINT (inherited as ignored?)")
    return "; ".join(why)


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--runs", type=int, default=20, help="consecutive launches (default 20)")
    p.add_argument("--experiment", default="mass_spring")
    p.add_argument("--samples", type=int, default=400, help="target samples (default 400)")
    p.add_argument(
        "--ros2cli",
        default=os.environ.get("CST_ROS2CLI_VENV") or os.path.join(ROOT, ".ros2cli"),
        help="the ros2cli venv (default $CST_ROS2CLI_VENV, else .ros2cli in the repository, "
        "where .ci/run installs it)",
    )
    p.add_argument(
        "--timeout", type=float, default=180.0, help="s to wait for the results (default 180)"
    )
    p.add_argument(
        "--wait", type=float, default=20.0, help="s to watch the exits after SIGINT (default 20)"
    )
    p.add_argument("--py-spy", help="py-spy executable: dump the stacks of a slow process")
    p.add_argument(
        "--dump-at", type=float, default=4.0, help="s after SIGINT to dump (default 4.0)"
    )
    p.add_argument("--native", action="store_true", help="py-spy --native (C frames too)")
    p.add_argument("--gdb", action="store_true", help="with --py-spy: gdb's native stacks too")
    p.add_argument("-v", "--verbose", action="store_true", help="every process's time per run")
    p.add_argument("--dir", help="scratch directory (default: a temporary one, removed)")
    a = p.parse_args(argv)
    # started as a background job without job control, this process and so `ros2 launch`
    # would inherit SIGINT as ignored: launch would never see the Ctrl-C (only its nodes)
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    venv = Path(a.ros2cli).resolve()
    if not (venv / "env.sh").is_file() or not os.access(venv / "bin" / "ros2", os.X_OK):
        print(
            f"no ros2cli venv at {a.ros2cli} (env.sh and bin/ros2): see docs/ros2.md, then "
            "pass --ros2cli VENV or set CST_ROS2CLI_VENV=VENV",
            file=sys.stderr,
        )
        return 2
    grace, where = launch_sigint_grace(venv)
    work = Path(a.dir or tempfile.mkdtemp(prefix="cst_ros2_stop_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"installing cst_ros into {work}/prefix ...", flush=True)
    prefix = install(str(venv), work)
    print(
        f"{a.runs} x `ros2 launch cst_ros cst_ros.launch.py experiment:={a.experiment} "
        f"samples:={a.samples}`, SIGINT to its group after the results; grace {grace:g} s "
        f"(sigterm_timeout, {where})"
    )
    print(
        f"{'#':>3} {'domain':>6} {'results s':>9} {'procs':>5} {'rc':>3} {'p50 s':>6} "
        f"{'max s':>6} {'launch s':>8}  slowest"
    )
    rows, all_times = [], []
    for i in range(1, a.runs + 1):
        row = one_run(i, venv, prefix, work, a, grace)
        why = verdict(row, grace)
        row["ok"] = not why
        rows.append(row)
        times = sorted(row["gone"].values())
        all_times += times
        slowest = max(row["gone"], key=row["gone"].get) if row["gone"] else None
        row["slowest"] = row["names"].get(slowest, "-")
        p50 = f"{statistics.median(times):.2f}" if times else "-"
        mx = f"{times[-1]:.2f}" if times else "-"
        launch_s = "-" if row.get("launch_s") is None else f"{row['launch_s']:.2f}"
        print(
            f"{i:>3} {row['domain']:>6} {row.get('to_results', 0):>9.1f} "
            f"{len(row['names']):>5} {row['rc']!s:>3} {p50:>6} {mx:>6} {launch_s:>8}  "
            f"{row['slowest']}"
            + (f"   notes: {', '.join(row['notes'])}" if row.get("notes") else "")
            + ("" if row["ok"] else f"   <-- FAILED: {why}"),
            flush=True,
        )
        if a.verbose:
            order = sorted(row["gone"].items(), key=lambda x: x[1])
            print("    " + ", ".join(f"{row['names'][p]} {s:.2f}" for p, s in order))
        for dump in row["dumps"]:
            print("    " + "\n    ".join(dump.splitlines()))
        if not row["ok"] or row.get("notes"):
            print("    " + "\n    ".join(row.get("out", "").splitlines()[-25:]))
    passed = sum(r["ok"] for r in rows)
    slow = {}
    for r in rows:
        slow[r["slowest"]] = slow.get(r["slowest"], 0) + 1
    noted = {}
    for r in rows:
        for n in r.get("notes", []):
            noted[n] = noted.get(n, 0) + 1
    summary = (
        f"\n{passed}/{len(rows)} runs: every process gone within the {grace:g} s grace, "
        f"the Ctrl-C seen by the launch, launch rc 0; runs with notes: "
        + (", ".join(f"{n} {c}x" for n, c in noted.items()) or "none")
    )
    if all_times:
        all_times.sort()
        summary += (
            f"; time to gone over {len(all_times)} processes: p50 "
            f"{statistics.median(all_times):.2f} s, max {all_times[-1]:.2f} s; "
            f"slowest per run: "
            + ", ".join(f"{n} {c}x" for n, c in sorted(slow.items(), key=lambda x: -x[1]))
        )
    print(summary)
    if not a.dir:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if passed == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
