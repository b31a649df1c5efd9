"""`cst-ros launch` never hangs or lies: Ctrl-C stops every node (no orphans, rc 130); a
killed process, an error result, a result of another run, a busy domain or a start-up
failure ends it with one line and rc 1."""

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from common_helpers import kill_run  # noqa: E402

from cst_ros.launch.graph import GRAPH  # noqa: E402
from cst_ros.ros.supervisor import pick_domain_id, process_alive  # noqa: E402


def test_ctrl_c_stops_every_node_and_leaves_no_orphans():
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cst_ros.cli",
            "launch",
            "mass_spring",
            "--verbose",  # the node lines: started pids, the mapper collecting
            "--no-record",
            "--samples",
            "100000",
            "--domain-id",
            str(pick_domain_id()),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    pids, lines = {}, []
    deadline = time.monotonic() + 120
    try:
        # every node started and the mapper collecting: the pipeline is busy
        for line in proc.stdout:
            lines.append(line)
            m = re.match(r"\[(\w+)\] started pid (\d+)", line)
            if m:
                pids[m.group(1)] = int(m.group(2))
            if len(pids) == len(GRAPH) and "[mapper]" in line and "waiting for" in line:
                break
            assert time.monotonic() < deadline, "".join(lines[-30:])
        assert len(pids) == len(GRAPH), "".join(lines[-30:])
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, rest[-2000:]
    assert "interrupted" in rest
    assert "Traceback" not in rest and "exited with code 0" in rest, rest[-3000:]
    gone_by = time.monotonic() + 10
    while any(process_alive(p) for p in pids.values()) and time.monotonic() < gone_by:
        time.sleep(0.1)
    assert not [n for n, p in pids.items() if process_alive(p)], "node processes left behind"


CLI = [sys.executable, "-m", "cst_ros.cli"]


@pytest.mark.parametrize("victim", ["mapper", "bag_recorder"])
def test_kill_9_of_one_process_ends_the_launch_with_one_line_fast(tmp_path, victim):
    # the full rotation over all eight processes: bench/bench_launch_kill.py
    r = kill_run(victim, str(tmp_path))
    assert r["killed"], r["output"][-3000:]
    assert r["rc"] == 1 and r["seconds"] < 10, (r["rc"], r["seconds"], r["output"][-3000:])
    assert len(r["errors"]) == 1 and re.fullmatch(
        rf"cst-ros launch: error: {victim} \(pid \d+\) was killed by SIGKILL during the run",
        r["errors"][0],
    ), r["errors"]
    assert not r["left"], f"left behind: {r['left']}"
    assert not r["bag"].startswith("unreadable"), r["bag"]
    assert r["recovered"] == (victim == "bag_recorder")
    assert r["tracebacks"] == 0, r["output"][-3000:]


def test_a_frozen_process_is_named_and_the_launch_ends_with_one_line(tmp_path):
    # SIGSTOP, not a death: nothing ends, its peers' RPCs would only time out; the
    # supervisor sees it stopped (/proc) and names it (the rotation over every process
    # kind: bench/bench_launch_kill.py --signal STOP)
    import signal

    r = kill_run("source_fvi", str(tmp_path), sig=signal.SIGSTOP)
    assert r["killed"], r["output"][-3000:]
    assert r["rc"] == 1 and r["named_seconds"] < 10, (r["rc"], r, r["output"][-3000:])
    assert len(r["errors"]) == 1 and re.fullmatch(
        r"cst-ros launch: error: source_fvi \(pid \d+\) stopped responding \(stopped by a "
        r"signal, e\.g\. SIGSTOP, for \d+ s\) during the run",
        r["errors"][0],
    ), r["errors"]
    assert not r["left"], f"left behind: {r['left']}"  # continued and stopped, or killed
    assert r["tracebacks"] == 0, r["output"][-3000:]


def _publish_latched(domain_id, topic, data, with_publisher=False):
    from std_msgs.msg import String

    from cst_ros.ros.background import BackgroundNode
    from cst_ros.ros.messages import latched_qos

    probe = BackgroundNode("_test_foreign_run", domain_id=domain_id)
    pub = probe.node.create_publisher(String, topic, latched_qos())
    pub.publish(String(data=data))
    return (probe, pub) if with_publisher else probe


def test_a_busy_domain_is_refused_and_a_result_of_another_run_is_not_taken(tmp_path):
    domain = pick_domain_id()
    probe, pub = _publish_latched(
        domain,
        "/target/fvi_no_transfer/result",
        json.dumps({"mode": "no_transfer", "run_id": "run-someone-else"}),
        with_publisher=True,
    )
    shared = None
    try:
        refused = subprocess.run(
            CLI + ["launch", "--no-record", "--domain-id", str(domain)],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert refused.returncode == 1, refused.stdout + refused.stderr
        assert refused.stderr.count("\n") == 1 and "already has participants" in refused.stderr
        # issue 28, F11: a run of ~5 s could end before the foreign latched result was
        # discovered. Here the event is waited for: the launch's monitor matched the
        # foreign result's writer (a reliable, latched sample is then delivered), in a run
        # whose own results are tens of seconds away (100000 samples); the launch refuses
        # a foreign result whenever it sees it, before its report
        shared = _busy_launch(tmp_path, domain, "--share-domain")
        deadline = time.monotonic() + 60
        while pub.get_subscription_count() == 0:
            assert shared.poll() is None, "the launch ended before it discovered the result"
            assert time.monotonic() < deadline, "the launch's monitor never matched"
            time.sleep(0.05)
        out, err = shared.communicate(timeout=60)
    finally:
        probe.close()
        if shared is not None and shared.poll() is None:
            shared.kill()
    assert shared.returncode == 1, out + err
    assert "a result of run 'run-someone-else', not of this run" in err
    assert "Traceback" not in out + err


def _experiment(tmp_path, name, change):
    """A copy of mass_spring's experiment file with ``change(params)`` applied: its path."""
    import yaml

    from cst_ros.core.config import load_parameters

    params = load_parameters("mass_spring")
    change(params)
    path = tmp_path / name
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    return path


def test_a_stage_that_fails_for_good_ends_the_launch_with_its_line(tmp_path):
    # issue 28, F10: the mapper logged "learning chi failed: ... call ~/learn to retry" and
    # the launch waited for its timeout; no launch retries a stage that failed on its
    # complete inputs with the run's read-only parameters
    def far(p):
        p["mapping"]["beta1"] = 1e-9  # no target transition matches

    cfg = _experiment(tmp_path, "far.yaml", far)
    t0 = time.monotonic()
    proc = subprocess.run(
        CLI
        + ["launch", str(cfg), "--quiet", "--no-record", "--samples", "200"]
        + ["--domain-id", str(pick_domain_id())],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("cst-ros launch: error:")]
    assert len(errors) == 1 and errors[0].startswith(
        "cst-ros launch: error: /chi/diagnostics: learning chi failed: beta1: no target "
        "transition lies within beta1=1e-09"
    ), proc.stderr
    assert "call ~/learn" not in errors[0]
    assert time.monotonic() - t0 < 60  # not the 300 s timeout
    assert "Traceback" not in proc.stdout + proc.stderr


def test_the_kind_the_user_s_own_experiment_names_is_drawn_without_allow_kind(tmp_path):
    # issue 28, F3: `launch --plot` said "could not draw ...: pass --allow-kind" (rc 0), and
    # launch has no --allow-kind: the kinds of its own experiment file are allowed
    (tmp_path / "cst_own_tasks.py").write_text(
        "from cst_ros.core.systems import DoubleMass\n\n\nclass Pair(DoubleMass):\n"
        '    """The double mass under a name of the user\'s own."""\n'
    )
    cfg = _experiment(
        tmp_path, "mine.yaml", lambda p: p["target"]["system"].update(kind="cst_own_tasks:Pair")
    )
    proc = subprocess.run(
        CLI
        + ["launch", str(cfg), "--quiet", "--plot", "--samples", "200", "--name", "own"]
        + ["--domain-id", str(pick_domain_id())],
        cwd=tmp_path,
        env={
            **os.environ,
            "PYTHONPATH": os.pathsep.join(
                filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")])
            ),
        },
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "could not draw" not in proc.stderr and "allow-kind" not in proc.stderr
    assert "pictures: runs/own/monitor.png, runs/own/transfer.png" in proc.stdout
    # and the evaluate the launch points to names the file, not the kind
    assert "evaluate runs/own/own.mcap --params mine.yaml" in proc.stdout
    # a plot by hand later takes the same file instead of --allow-kind; without either the
    # bag alone may not import the module
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    bag_plot = CLI + ["bag", "plot", "runs/own/own.mcap", "--out", "again"]
    refused = subprocess.run(bag_plot, cwd=tmp_path, env=env, capture_output=True, text=True)
    assert refused.returncode == 1 and "--allow-kind cst_own_tasks:Pair" in refused.stderr
    drawn = subprocess.run(
        bag_plot + ["--params", "mine.yaml"], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert drawn.returncode == 0, drawn.stderr[-2000:]
    assert (tmp_path / "again" / "monitor.png").is_file()


def _busy_launch(tmp_path, domain, *extra, record=False):
    """A launch whose run lasts long (100000 samples), by default without recording."""
    return subprocess.Popen(
        CLI
        + ["launch", "--quiet", "--domain-id", str(domain), "--samples", "100000"]
        + ([] if record else ["--no-record"])
        + list(extra),
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_the_first_error_result_ends_the_launch(tmp_path):
    domain = pick_domain_id()
    proc = _busy_launch(tmp_path, domain)
    probe = None
    try:
        first = proc.stdout.readline()
        run_id = re.search(r"run id (run-\w+)", first).group(1)
        probe = _publish_latched(
            domain,
            "/source/fvi/result",
            json.dumps({"mode": "source", "run_id": run_id, "error": "boom"}),
        )
        out, err = proc.communicate(timeout=60)
    finally:
        if probe is not None:
            probe.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out + err
    assert "cst-ros launch: error: /source/fvi/result: the run failed: boom" in err
    assert "Traceback" not in out + err


def test_a_start_up_failure_is_one_line_and_rc_1(tmp_path):
    # a node's own option out of range: the simulators refuse to start (a bad experiment
    # parameter is refused before any process starts: test_launch_inputs)
    cfg = _experiment(tmp_path, "bad.yaml", lambda p: p.update(batch_size=0))
    proc = subprocess.run(
        CLI + ["launch", str(cfg), "--quiet", "--domain-id", str(pick_domain_id())],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr  # not 134 (SIGABRT)
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("cst-ros launch: error:")]
    # both simulators declare batch_size: whichever exits first is reported
    assert len(errors) == 1 and re.search(
        r"error: (source|target)_simulator \(pid \d+\) exited with code 1: .*batch_size",
        errors[0],
    ), proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr


def test_a_node_with_a_missing_params_file_says_so_in_one_line(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "cst_ros.nodes.mapper_node",
            "--ros-args",
            "--params-file",
            str(tmp_path / "nope.yaml"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    assert proc.stdout == "" and proc.stderr.count("\n") == 1, proc.stderr
    assert "cannot start: --params-file" in proc.stderr and "No such file" in proc.stderr


@pytest.mark.parametrize("record", [False, True], ids=["no_record", "recorded"])
def test_a_message_the_monitor_cannot_handle_is_logged_and_ends_the_launch_at_once(
    tmp_path, record
):
    # a /cst_ros/sent report whose matched count is no number: the monitor's callback fails;
    # that is one log line and the end of the launch (recorded: while it starts the run),
    # not a run that goes on as if nothing happened or a wait for the timeout
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from cst_ros.ros.background import BackgroundNode

    domain = pick_domain_id()
    timeout = 200
    proc = _busy_launch(tmp_path, domain, "--timeout", str(timeout), record=record)
    probe = None
    try:
        proc.stdout.readline()  # the launch line: the domain is in use from now on
        t0 = time.monotonic()
        probe = BackgroundNode("_test_bad_report", domain_id=domain)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        bad = DiagnosticArray(
            status=[
                DiagnosticStatus(
                    name="/_test_bad_report",
                    values=[KeyValue(key="matched /chi", value="many")],
                )
            ]
        )
        probe.node.create_publisher(DiagnosticArray, "/cst_ros/sent", qos).publish(bad)
        out, err = proc.communicate(timeout=90)
        seconds = time.monotonic() - t0
    finally:
        if probe is not None:
            probe.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out + err
    assert seconds < 60 < timeout, seconds
    assert "_cst_launch_monitor: a callback failed: " in err, err
    errors = [ln for ln in err.splitlines() if ln.startswith("cst-ros launch: error:")]
    # recorded: found by the start-up's waits ("while starting" from the wait for matches)
    suffix = "( while starting)?" if record else ""
    assert len(errors) == 1 and re.fullmatch(
        re.escape(
            "cst-ros launch: error: the launch monitor failed: /cst_ros/sent: cannot handle a "
            "message: ValueError: invalid literal for int() with base 10: 'many'"
        )
        + suffix,
        errors[0],
    ), err
    assert "Traceback" not in out + err


def test_launch_restores_the_signal_handlers_it_installed(tmp_path, monkeypatch, capsys):
    # cst-ros launch run in-process (as `cst_ros.cli` does) with a start-up that fails at
    # once: one error line, rc 1, and the caller's SIGINT/SIGTERM handlers are back
    from cst_ros.launch import main as launch

    seen = {}

    def failing_start(*_args, **_kwargs):
        seen["during"] = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
        raise RuntimeError("no graph today")

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(launch, "start_graph", failing_start)
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    assert launch.main(["--no-record", "--domain-id", str(pick_domain_id())]) == 1
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    assert seen["during"] != before  # the launch's own handlers while it ran
    assert capsys.readouterr().err == "cst-ros launch: error: no graph today\n"


def test_the_parts_of_a_run_on_several_hosts_are_checked_before_anything_starts(tmp_path, capsys):
    from cst_ros.launch.args import parse_args
    from cst_ros.launch.graph import GROUPS, parse_nodes

    assert parse_nodes("models,source_fvi") == ["mapper", "source_fvi", "transfer"]
    assert parse_nodes("simulators") == list(GROUPS["simulators"])
    assert parse_args(["--nodes", "learners"]).distributed
    assert not parse_args([]).distributed
    for argv, says in (
        (["--nodes", "mapper,planner"], "unknown process 'planner'"),
        (["--join"], "--join needs --nodes"),
        (["--join", "--nodes", "models", "--wait", "0"], "--wait must be > 0"),
    ):
        with pytest.raises(SystemExit):
            parse_args(argv)
        assert says in capsys.readouterr().err
    # one domain for all hosts: a random one cannot be shared
    env = {k: v for k, v in os.environ.items() if k != "ROS_DOMAIN_ID"}
    done = subprocess.run(
        CLI + ["launch", "--join", "--nodes", "models"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 1 and done.stderr.strip().endswith(
        "give the same --domain-id (or ROS_DOMAIN_ID) on every host"
    ), done.stderr
    # a joiner with no lead on its domain gives up after --wait with the reason
    done = subprocess.run(
        CLI
        + ["launch", "--join", "--nodes", "models", "--wait", "2"]
        + ["--domain-id", str(pick_domain_id())],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 1, done.stdout + done.stderr
    assert "timed out after 2 s waiting for a lead's /cst_ros/experiment" in done.stderr
    assert "Traceback" not in done.stderr


def test_a_joiner_with_another_experiment_file_is_refused_with_the_difference(tmp_path):
    from common_helpers import Lines, small_params, write_params

    from cst_ros.ros.supervisor import Supervisor

    mine = small_params(5, 400, fvi_samples=600, n_starts=100, max_outer=6)
    theirs = small_params(5, 400, fvi_samples=600, n_starts=100, max_outer=6)
    theirs["mapping"]["beta1"] = 0.5
    lead_file = write_params(tmp_path / "lead.yaml", mine)
    join_file = write_params(tmp_path / "join.yaml", theirs)
    out = Lines()
    domain = str(pick_domain_id())  # a fresh one: the lead refuses a busy domain
    with Supervisor(output=out) as sup:
        sup.start(
            "lead",
            CLI
            + ["launch", lead_file, "--no-record", "--nodes", "learners", "--domain-id", domain],
            cwd=tmp_path,
        )
        assert out.wait_line("lead", "waiting up to", timeout=60), out.text()[-3000:]
        joiner = subprocess.run(
            CLI
            + ["launch", join_file, "--join", "--nodes", "models", "--domain-id", domain]
            + ["--wait", "30"],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=90,
        )
        assert sup.processes["lead"].poll() is None  # the lead still waits for its nodes
    assert joiner.returncode == 1, joiner.stdout + joiner.stderr
    assert joiner.stderr.strip().splitlines()[-1] == (
        "cst-ros launch: error: "
        f"{join_file} on this host differs from the lead's run: "
        "mapping.beta1: here 0.5, the lead 0.9"
    ), joiner.stderr
    assert "started pid" not in joiner.stdout  # nothing started


def test_kill_9_of_the_launch_itself_leaves_no_process_and_a_finished_bag(tmp_path):
    from common_helpers import Lines

    from cst_ros.bag.counts import check
    from cst_ros.ros.supervisor import Supervisor

    out = Lines()
    with Supervisor(output=out) as sup:
        launch = sup.start(
            "launch",
            CLI + ["launch", "mass_spring", "--samples", "200", "--name", "k", "--verbose"],
            cwd=tmp_path,
        )
        assert out.wait_text(lambda t: "outer iteration 1:" in t, timeout=120), out.text()[-3000:]
        # the launch's own processes ("[launch] [mapper] started pid N"), not the launch
        names = {int(p): n for n, p in re.findall(r"\] \[(\w+)\] started pid (\d+)", out.text())}
        pids = set(names)
        assert len(pids) == len(GRAPH) + 1  # the nodes and the recorder
        os.kill(launch.pid, signal.SIGKILL)
        gone_by = time.monotonic() + 10
        while any(process_alive(p) for p in pids) and time.monotonic() < gone_by:
            time.sleep(0.1)
        left = [p for p in pids if process_alive(p)]
        for p in left:  # a failing run must not leave them running on
            os.kill(p, signal.SIGKILL)
    assert not left, (
        f"left behind after the launch was killed: {[names[p] for p in left]}\n"
        + out.text()[-4000:]
    )
    # the recorder got SIGTERM and finished its bag: readable, not cut
    result = check(tmp_path / "runs" / "k" / "k.mcap")
    assert not result["truncated"], result["problems"]


def test_ctrl_c_of_a_joiner_waiting_for_its_lead_is_rc_130_without_an_error(tmp_path):
    proc = subprocess.Popen(
        CLI + ["launch", "--join", "--nodes", "models", "--domain-id", str(pick_domain_id())],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        for line in proc.stdout:
            if "waiting up to" in line:
                break
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert err.strip() == "cst-ros launch: interrupted while waiting for the lead", err


def test_model_learned_goes_to_the_three_target_fvi_nodes_only():
    from cst_ros.launch.args import parse_args
    from cst_ros.launch.graph import start_nodes

    class Recorder:
        def __init__(self):
            self.started = {}

        def start(self, proc, cmd):
            self.started[proc] = cmd

    for model in ("simulator", "learned"):
        args = parse_args(["mass_spring", "--model", model])
        args.params_file, args.nodes = "x.yaml", [proc for proc, *_ in GRAPH]
        sup = Recorder()
        start_nodes(sup, args, 300, 1, "run-x", gated=False)
        has = {p for p, cmd in sup.started.items() if f"model:={model}" in cmd}
        assert has == {"fvi_transfer", "fvi_no_transfer", "fvi_uniform"}, (model, has)
    assert parse_args(["mass_spring"]).model == "simulator"


def test_a_client_outside_the_run_is_served_and_its_requests_are_reported_as_foreign(
    cartpole_drive_run,
):
    # the msg_docs invite users to query the live pi_tr: a second client sending batches
    # as fast as it is answered, during the whole run (conftest's flooded cart-pole
    # launch), must not fail it or withhold its results, and the bag check counts its
    # requests apart from the run's own
    r = cartpole_drive_run
    assert r["answered"], "the outside client was never answered"
    line = next(x for x in r["out"].splitlines() if x.startswith("bag check: "))
    m = re.search(
        r"complete: 0 lost, .*; foreign traffic, not of this run: (\d+) message\(s\) from "
        r"1 client\(s\) on /pi_tr/request",
        line,
    )
    assert m and int(m.group(1)) >= r["answered"], line
    assert json.loads(open(r["json"]).read())["arms"], "results withheld"
    assert "Traceback" not in r["out"]


def test_a_frozen_host_is_named_by_the_lead_within_10_s(tmp_path):
    # the joiner's launch and its nodes all stopped (a host frozen): nothing on that host
    # can say so, the lead's /proc watch does not see them; their participants stop
    # announcing and the 7 s lease ends them in the lead's graph
    from common_helpers import Lines, _family_tree, small_params, write_params

    from cst_ros.ros.supervisor import Supervisor

    params = write_params(
        tmp_path / "p.yaml", small_params(5, 400, fvi_samples=600, n_starts=100, max_outer=6)
    )
    out = Lines()
    domain = str(pick_domain_id())
    frozen = set()
    with Supervisor(output=out) as sup:
        try:
            sup.start(
                "lead",
                CLI + ["launch", params, "--no-record", "--nodes", "learners"]
                + ["--domain-id", domain, "--wait", "60"],
                cwd=tmp_path,
            )  # fmt: skip
            assert out.wait_line("lead", "waiting up to", timeout=60), out.text()[-3000:]
            joiner = sup.start(
                "joiner",
                CLI + ["launch", params, "--join", "--nodes", "models,simulators"]
                + ["--domain-id", domain],
                cwd=tmp_path,
            )  # fmt: skip
            # the run is under way: the lead's source FVI works (the joiner's nodes are up);
            # the launch's own progress line of its first round
            assert out.wait_line("lead", "source       round 1:", timeout=90), out.text()[-3000:]
            frozen = _family_tree(joiner.pid)
            for pid in frozen:
                os.kill(pid, signal.SIGSTOP)
            t0 = time.monotonic()
            assert out.wait_line("lead", "cst-ros launch: error:", timeout=30), out.text()[-3000:]
            named_after = time.monotonic() - t0
            rc = sup.processes["lead"].wait(timeout=30)  # then it stops its own nodes
        finally:
            for pid in frozen:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
    errors = [ln for ln in out.lines("lead") if "cst-ros launch: error:" in ln]
    assert rc == 1 and len(errors) == 1, out.text()[-3000:]
    assert "left the ROS graph (no DDS announcement for 7 s: frozen" in errors[0], errors
    for node in ("/source/simulator", "/target/simulator", "/mapper", "/transfer"):
        assert node in errors[0], errors
    assert named_after < 10, named_after
