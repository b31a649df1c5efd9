"""Helpers shared by the test modules that start processes or build small parameter sets.

Not a conftest: imported by name (pytest puts test/ on sys.path).

- :class:`Lines`: the supervisor's :class:`cst_ros.ros.supervisor.LineBuffer` with a
  process's lines: a test waits for a line to appear instead of sleeping.
- :func:`small_params`: the mass-spring parameters, made small enough for a test graph.
- :func:`tiny_config`: such parameters written as a ROS parameter file.
- :func:`small_reference`: a coarse reference controller and a private cache for them.
- :func:`pip_install_prefix`: a (non-editable) install of the package into a prefix.
- :func:`watch_sockets`: every socket of a process tree, sampled with ``ss`` while it runs.
- :func:`small_recorded_run`: one recorded launch of small parameters (conftest's
  session fixture of the same name shares it between test modules).
- :func:`kill_run`: a recorded launch with one of its processes killed or frozen
  (test_launch.py, and bench/bench_launch_kill.py's rotation over every process).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

from cst_ros.core.config import load_parameters
from cst_ros.ros.supervisor import LineBuffer, Supervisor, process_alive


class Lines(LineBuffer):
    """Supervisor output sink: all process output, searchable while the processes run."""

    def lines(self, process: str) -> list[str]:
        """The lines of ``process`` (``[process] `` prefixed)."""
        return [ln for ln in self.text().splitlines() if ln.startswith(f"[{process}] ")]

    def wait_line(self, process: str, needle: str, timeout: float = 20.0) -> bool:
        """Wait until a line of ``process`` contains ``needle``; False after ``timeout`` s."""
        prefix = f"[{process}] "
        return self.wait_text(
            lambda text: any(needle in ln for ln in text.splitlines() if ln.startswith(prefix)),
            timeout,
        )


def small_params(
    seed: int,
    samples: int,
    *,
    fvi_samples: int,
    n_starts: int,
    max_outer: int,
    monitor_starts: int | None = None,
    experiment: str = "mass_spring",
) -> dict:
    """``experiment``'s parameters with the given sizes (nested, as the file has them)."""
    p = load_parameters(experiment)
    p["source"]["fvi_samples"] = fvi_samples
    p["evaluation"]["n_starts"] = n_starts
    if monitor_starts is not None:
        p["evaluation"]["monitor_starts"] = monitor_starts
    p["fvi"]["max_outer"] = max_outer
    if seed is not None:
        p["seed"] = seed
    if samples is not None:
        p["samples"] = samples
    return p


def write_params(path: Path, params: dict) -> str:
    """Write ``params`` as a ROS parameter file for every node (``/**``); its path."""
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    return str(path)


def tiny_config(tmp_path: Path, **sizes: int) -> str:
    """A parameter file of a tiny mass-spring run in ``tmp_path`` (the CLI tests' grid)."""
    params = small_params(None, None, **{"fvi_samples": 300, "n_starts": 40, **sizes})
    return write_params(tmp_path / "tiny.yaml", params)


def small_reference(monkeypatch, tmp_path: Path) -> None:
    """Reference controllers for tiny in-process runs: coarse grids (the real mass one,
    2.2 M nodes, takes a minute and 3 GB; the cart-pole's look-ahead ~20 s) and the cache
    in ``tmp_path``."""
    from cst_ros.core import reference

    monkeypatch.setenv("CST_ROS_CACHE_DIR", str(tmp_path / "reference_cache"))
    box = ((-1.5, 3.5), (-4.5, 4.5)) * 2
    spec = reference.ReferenceSpec(depth=1, box=box, counts=(11, 9, 5, 5))
    monkeypatch.setitem(reference.REFERENCE_SPECS, "double_mass", spec)
    box = (None, (-10.0, 10.0), (-2.5, 2.5), (-5.0, 5.0))
    spec = reference.ReferenceSpec(depth=1, box=box, counts=(12, 9, 5, 5))
    monkeypatch.setitem(reference.REFERENCE_SPECS, "cartpole", spec)


def pip_install_prefix(
    source: Path | str, prefix: Path | str, cwd: Path | str
) -> subprocess.CompletedProcess:
    """``pip install --no-deps`` of ``source`` (the repo or a wheel) into ``prefix``.

    --ignore-installed: without it pip uninstalls the venv's own (editable) cst_ros.
    """
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--ignore-installed",
            "--prefix",
            str(prefix),
            str(source),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
    )


def ros2cli_venv() -> Path:
    """The real ROS 2 CLI's venv named by ``$CST_ROS2CLI_VENV``, or a skip with the reason.

    Only the variable: a machine path here would skip on every other machine, and `.ci/run`
    installs the CLI and sets it (docs/ros2.md).
    """
    import pytest

    where = os.environ.get("CST_ROS2CLI_VENV")
    if not where:
        pytest.skip(
            "the real ros2 CLI is not installed: set CST_ROS2CLI_VENV to a venv with the "
            "Jazzy ros2cli, its bin/ros2 and an env.sh (docs/ros2.md; .ci/run makes one)"
        )
    venv = Path(where).resolve()
    if not (venv / "env.sh").is_file() or not os.access(venv / "bin" / "ros2", os.X_OK):
        pytest.skip(f"CST_ROS2CLI_VENV={where}: no env.sh and bin/ros2 there")
    return venv


def ros2cli_env(venv: Path, tmp: Path, domain_id: int | str) -> dict:
    """The environment of the ros2cli venv's `. env.sh`, on ``domain_id``, with its ROS
    home (and logs) under ``tmp``."""
    dump = subprocess.run(
        ["bash", "-c", f". '{venv}/env.sh' && env -0"],
        capture_output=True,
        check=True,
        env={"PATH": os.environ["PATH"], "HOME": str(tmp)},
    )
    env = dict(kv.split("=", 1) for kv in dump.stdout.decode().split("\0") if "=" in kv)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_HOME"] = str(tmp / "ros_home")
    env["ROS_LOG_DIR"] = str(tmp / "ros_home" / "log")
    return env


_PID = re.compile(r"pid=(\d+),")


def _family_tree(pid: int) -> set[int]:
    """``pid`` and its descendants."""
    out, todo = {pid}, [pid]
    while todo:
        p = todo.pop()
        try:
            children = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        for c in map(int, children):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def _sockets(pids: set[int]) -> dict[int, set[str]]:
    """{pid: {local address:port}} of every TCP/UDP socket (any state) of ``pids``."""
    text = subprocess.run(
        ["ss", "-H", "-uatnp"], capture_output=True, text=True, timeout=10
    ).stdout
    found: dict[int, set[str]] = {}
    for line in text.splitlines():
        fields = line.split()
        if len(fields) < 6:
            continue
        for pid in map(int, _PID.findall(line)):
            if pid in pids:
                found.setdefault(pid, set()).add(fields[4])
    return found


def watch_sockets(proc: subprocess.Popen, seconds: float, until=None) -> dict[int, set[str]]:
    """{pid: local addresses} of ``proc`` and its descendants, sampled every 0.2 s until it
    ends, ``seconds`` pass or ``until(seen)`` holds."""
    seen: dict[int, set[str]] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and proc.poll() is None:
        for pid, addrs in _sockets(_family_tree(proc.pid)).items():
            seen.setdefault(pid, set()).update(addrs)
        if until is not None and until(seen):
            break
        time.sleep(0.2)
    return seen


def _flood(domain_id: int, done, answered: list) -> None:
    """A client outside the run: pi_tr queries of 200 states, as fast as answered."""
    import numpy as np

    from cst_ros.ros.rpc import ArrayRpcClient, RpcError

    with ArrayRpcClient("/pi_tr/request", "/pi_tr/reply", domain_id=domain_id) as c:
        while not done.is_set():
            if not c.wait_for_server(0.5):
                continue
            try:
                c.query(np.zeros((200, 4)), timeout=5)
                answered.append(1)
            except (RpcError, TimeoutError):
                pass  # "no pi_tr yet" before it is built; gone at the end


def small_recorded_run(
    workdir: Path,
    domain_id: int,
    experiment: str = "mass_spring",
    drive: float = 2.0,
    flood: bool = False,
) -> dict:
    """A recorded `cst-ros launch --drive` of small parameters on the default network.

    In ``workdir``: ``small.yaml`` (the parameters), ``result.json`` and the bag
    ``runs/rec/rec.mcap``. Every socket of its processes is sampled while it runs (None
    without ``ss``). ``flood``: a client outside the run queries ``/pi_tr/request`` all
    along (``answered``: how many of its queries were answered). Returns dict ``dir``,
    ``params``, ``bag``, ``json``, ``out``, ``seen``, ``answered``.
    """
    import threading

    answered: list = []
    done = threading.Event()
    flooder = threading.Thread(target=_flood, args=(domain_id, done, answered), daemon=True)
    if flood:
        flooder.start()
    params = small_params(
        5, 400, fvi_samples=600, n_starts=100, max_outer=6, experiment=experiment
    )
    cfg = write_params(workdir / "small.yaml", params)
    env = {k: v for k, v in os.environ.items() if k != "CST_ROS_NETWORK"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "cst_ros.cli", "launch", cfg, "--name", "rec"]  # concise
        + ["--domain-id", str(domain_id), "--json", str(workdir / "result.json")]
        + ["--drive", str(drive)]
        + (["--share-domain"] if flood else []),  # the flooding client is already there
        cwd=workdir,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        seen = watch_sockets(proc, 240) if shutil.which("ss") else None
        out, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
        done.set()
        if flood:
            flooder.join(10)
    assert proc.returncode == 0, out[-3000:]
    return {
        "dir": workdir,
        "params": cfg,
        "bag": str(workdir / "runs" / "rec" / "rec.mcap"),
        "json": str(workdir / "result.json"),
        "out": out,
        "seen": seen,
        "answered": len(answered),
    }


_STARTED = re.compile(r"^\[(\w+)\] started pid (\d+)")
_UNDER_WAY = re.compile(r"^\[source_fvi\] .*outer iteration 1:")


def kill_run(
    victim: str,
    workdir: str,
    experiment: str = "mass_spring",
    samples: int | None = None,
    timeout: float = 120.0,
    sig: int = signal.SIGKILL,
) -> dict:
    """One recorded launch with ``victim`` sent ``sig`` (SIGKILL; SIGSTOP: frozen) once the
    run is under way (the source FVI's first outer iteration is in the output); a dict of
    figures: exit code, seconds to the exit and to the error line that names the process,
    the error lines, processes left, whether the bag is readable or was recovered.
    (test_launch.py; the rotation over every process: bench/bench_launch_kill.py)"""
    import contextlib
    import threading

    from cst_ros.bag.counts import check
    from cst_ros.bag.reader import BagError

    name = f"kill_{victim}_{time.strftime('%H%M%S')}"
    cmd = [sys.executable, "-m", "cst_ros.cli", "launch", experiment, "--name", name, "--verbose"]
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
