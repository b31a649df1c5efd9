"""controller_node as a process, driven from outside like a robot would: joint_states in,
commands out (the core's pieces: test_core_closed_loop.py).

One controller process per test is fed states and policies by a probe node
and watched through its commands, diagnostics and log lines: no policy -> no command
(said once); pi_tr at once, then a better FVI policy, swapped between two states; stale
states stop the commands (one line) until states come back; a state far outside the box,
a repeated stamp and a pi_tr with an action outside the set are refused, the node keeps
running, and no command outside the action set is ever sent.
"""

import json
import threading

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from bag_helpers.fixtures import wait_for  # noqa: E402
from common_helpers import Lines, small_params, write_params  # noqa: E402
from std_msgs.msg import Float64MultiArray, String  # noqa: E402

from cst_ros.core.config import ExperimentConfig, config_path  # noqa: E402
from cst_ros.core.tasks import make_system  # noqa: E402
from cst_ros.launch.graph import node_command  # noqa: E402
from cst_ros.ros.arrays import joint_state_msg  # noqa: E402
from cst_ros.ros.background import BackgroundNode  # noqa: E402
from cst_ros.ros.messages import (  # noqa: E402
    COMMANDS,
    JOINT_STATES,
    PI_TR,
    encode_json,
    encode_psi,
    latched_qos,
)
from cst_ros.ros.supervisor import Supervisor, pick_domain_id  # noqa: E402


def target_system():
    return make_system(**ExperimentConfig.from_yaml(config_path("mass_spring")).target.system)


# -- the node, as a process -----------------------------------------------------------
class Plant:
    """The test's side: publishes joint_states and policies, records commands."""

    def __init__(self, domain_id):
        self.bg = BackgroundNode("_test_plant", domain_id=domain_id)
        n = self.bg.node
        self.js = n.create_publisher(
            JOINT_STATES.msg_type, "/target/joint_states", JOINT_STATES.profile()
        )
        self.pi_tr = n.create_publisher(PI_TR.msg_type, "/pi_tr", latched_qos())
        self.psi = {}
        self.result = {}
        self.commands, self.cv = [], threading.Condition()
        self.t = 0
        n.create_subscription(COMMANDS.msg_type, "/target/commands", self._on_cmd, 100)

    def _on_cmd(self, msg):
        with self.cv:
            self.commands.append(list(msg.data))
            self.cv.notify_all()

    def state(self, x, stamp_step=1, **kw):
        self.t += stamp_step
        stamp = rclpy.time.Time(seconds=1000 + self.t * 0.2).to_msg()
        x = list(x)
        self.js.publish(
            joint_state_msg(["mass1", "mass2"], [x[0], x[2]], [x[1], x[3]], [0.0, 0.0], stamp)
        )

    def wait_commands(self, n, timeout=20.0):
        with self.cv:
            self.cv.wait_for(lambda: len(self.commands) >= n, timeout)
            return list(self.commands)

    def fvi(self, node, psi, score, run_id="run-test"):
        n = self.bg.node
        if node not in self.psi:
            self.psi[node] = n.create_publisher(Float64MultiArray, f"{node}/psi", latched_qos())
            self.result[node] = n.create_publisher(String, f"{node}/result", latched_qos())
        self.psi[node].publish(encode_psi(np.asarray(psi), "quadratic", "transfer"))
        self.result[node].publish(
            encode_json(
                {
                    "mode": "transfer",
                    "psi_alg4": list(psi),
                    "alg4_final_reward": score,
                    "run_id": run_id,
                }
            )
        )

    def close(self):
        self.bg.close()


def pi_tr_msg(actions=(10.0,)):
    """pi_tr pairs: a few states, each with an action of ``actions`` (cycled)."""
    from cst_ros.ros.arrays import batch_to_msg

    rng = np.random.default_rng(0)
    S = rng.uniform(-1, 3, (40, 4))
    a = np.resize(np.asarray(actions, dtype=float), 40)
    return batch_to_msg(np.column_stack([S, a]), tags=["action_set:[-15, -10, 0, 10, 15]"])


@pytest.fixture
def controller(tmp_path):
    params = write_params(
        tmp_path / "p.yaml", small_params(0, 200, fvi_samples=300, n_starts=20, max_outer=3)
    )
    domain = pick_domain_id()
    out = Lines()
    sup = Supervisor(domain_id=domain, output=out)
    plant = Plant(domain)

    def start(**extra):
        sup.start(
            "controller",
            node_command(
                "controller_node", "/target", "controller", params, {"role": "target", **extra}
            ),
        )
        sup.wait_for_graph(nodes=["/target/controller"], timeout=30)
        # its subscription matched our publisher: a state now reaches it
        wait_for(
            lambda: plant.js.get_subscription_count() > 0, 20, "the controller's subscription"
        )
        return out

    try:
        yield start, plant, out, sup
    finally:
        plant.close()
        sup.stop()
        sup.close()


def _local_pi_tr(msg):
    from cst_ros.core.transferred_policy import TransferredPolicy
    from cst_ros.ros.arrays import msg_to_batch

    rows = msg_to_batch(msg)
    sys_ = target_system()
    t = ExperimentConfig.from_yaml(config_path("mass_spring")).transfer
    pol = TransferredPolicy(beta2=t.beta2, n_neighbors=t.n_neighbors)
    return pol.fit_pairs(rows[:, :4], rows[:, 4], sys_.actions, sys_.space())


PSI = [0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 3.0]  # quadratic, 9 features


def _greedy_action(psi, state):
    from cst_ros.core.features import Features
    from cst_ros.core.policies import GreedyPolicy

    sys_ = target_system()
    pol = GreedyPolicy(sys_, Features.for_system("quadratic", sys_), np.array(psi), 0.8)
    return float(pol.predict(np.asarray(state)[None])[0])


STATES = [[0.5, 0.1, 1.0, -0.2], [1.5, -0.4, 0.2, 0.3], [2.5, 1.0, -0.5, 0.0]]


def test_no_policy_no_command_then_pi_tr_then_a_better_fvi_policy(controller):
    start, plant, out, _ = controller
    start(run_id="run-test")
    for x in STATES:
        plant.state(x)
    assert out.wait_line("controller", "no policy yet: not commanding")
    msg = pi_tr_msg(actions=(10.0, -10.0, 0.0))
    plant.pi_tr.publish(msg)
    assert out.wait_line("controller", "policy: none -> pi_tr")
    plant.state(STATES[0])
    cmds = plant.wait_commands(1)
    # nothing for the states before the policy; pi_tr's action equals the library's
    assert cmds == [[float(_local_pi_tr(msg).predict(np.array([STATES[0]]))[0])]]
    plant.fvi("/target/fvi_no_transfer", PSI, 5.0)
    assert out.wait_line("controller", "policy: pi_tr -> fvi:/target/fvi_no_transfer (score 5)")
    plant.fvi("/target/fvi_uniform", [0.5 * p for p in PSI], 4.0)  # worse: not taken
    plant.fvi("/target/fvi_transfer", PSI, 9.0, run_id="run-other")  # another run: refused
    assert out.wait_line("controller", "/target/fvi_transfer/result: rejected: a result of run")
    for x in STATES[1:]:
        plant.state(x)
    cmds = plant.wait_commands(3)
    assert cmds[1:] == [[_greedy_action(PSI, x)] for x in STATES[1:]]
    assert len(cmds) == 3  # one command per state, none twice
    text = "\n".join(out.lines("controller"))
    assert text.count("no policy yet") == 1 and "fvi_uniform (score 4)" not in text


def test_stale_states_stop_the_commands_until_they_come_back(controller):
    start, plant, out, _ = controller
    start(stale_periods=3.0)
    plant.pi_tr.publish(pi_tr_msg())
    assert out.wait_line("controller", "policy: none -> pi_tr")
    plant.state(STATES[0])
    plant.wait_commands(1)
    # no state for 3 periods (0.6 s): one line, however long it stays so
    assert out.wait_line("controller", "joint_states stale for more than 3 periods (0.6 s)")
    plant.state(STATES[1])
    assert out.wait_line("controller", "joint_states are back: commanding again")
    assert len(plant.wait_commands(2)) == 2
    assert "\n".join(out.lines("controller")).count("stale for more") == 1


def test_bad_states_and_a_bad_pi_tr_are_refused_and_the_node_keeps_running(controller):
    start, plant, out, sup = controller
    start()
    plant.pi_tr.publish(pi_tr_msg(actions=(3.0,)))  # 3 N is not in the action set
    assert out.wait_line("controller", "/pi_tr: rejected: column a2")
    plant.pi_tr.publish(pi_tr_msg(actions=(15.0,)))
    assert out.wait_line("controller", "policy: none -> pi_tr")
    plant.state([100.0, 0.0, 0.0, 0.0])  # 24 box widths beyond
    assert out.wait_line("controller", "x1 = [100.0] beyond the task's box by more than 3")
    plant.state(STATES[0], stamp_step=0)  # the same stamp again
    assert out.wait_line("controller", "(a repeat?); no command")
    plant.state(STATES[1])
    cmds = plant.wait_commands(1)
    assert cmds == [[15.0]] and sup.processes["controller"].poll() is None


# -- closed loop, recorded by a real launch: the bag's trajectory is the library's -------
@pytest.mark.parametrize("run", ["small_recorded_run", "cartpole_drive_run"])
def test_the_recorded_closed_loop_equals_the_library_roll_out(run, request):
    from cst_ros import bag_evaluate
    from cst_ros.bag_drive import check_drives

    r = request.getfixturevalue(run)
    latest, _ = bag_evaluate.read_run(r["bag"])
    setup, _ = bag_evaluate.build_setup(latest)
    legs = check_drives(r["bag"], setup)
    # best: pi_tr first, then the best FVI policy, each from its own reset
    assert [leg["policy"] for leg in legs][:1] == ["pi_tr"] and len(legs) == 2, legs
    assert legs[1]["policy"].startswith("fvi:/target/fvi_")
    assert legs[0]["start"] == legs[1]["start"]  # both legs from the one reset_seed start
    steps = round(2.0 / setup.target.dt)
    for leg in legs:
        # no process noise: every step of the plant from its recorded state with the command
        # it applied gives the next recorded state, bit for bit
        assert leg["steps"] == steps and leg["replay_difference"] == 0.0, leg["policy"]
        # every command is the policy's action at its state, or one that came after the
        # plant's step (the previous one applied), as many as the controller counted; on a
        # loaded machine a 10 Hz loop misses few (CI: 1 of 20 once, latency p99 63 ms)
        assert leg["unexplained"] == 0 and leg["late"] == leg["reported_late"], leg
        assert leg["late"] <= steps // 4, leg
        if leg["late"] == 0:  # then the whole trajectory is the library's own roll-out
            assert leg["state_difference"] == 0.0 and leg["commands_differ"] == 0, leg
    drive = json.loads(open(r["json"]).read())["closed_loop"]
    assert drive["policy"] == legs[1]["policy"] and drive["applied_late"] == legs[1]["late"]
    line = next(ln for ln in r["out"].splitlines() if ln.startswith("closed loop: "))
    assert f"{steps} steps" in line and f"with {legs[1]['policy']}" in line
    assert "before it" in line and "with pi_tr" in line


def test_bag_plot_draws_the_drive_the_arms_and_the_transfer(small_recorded_run, tmp_path):
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "cst_ros.cli", "bag", "plot", small_recorded_run["bag"]]
        + ["--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    for name in ("drive", "monitor", "transfer"):
        png = tmp_path / f"{name}.png"
        assert f"{name}: {png}" in proc.stdout
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_the_step_checks_find_a_wrong_command_and_a_wrong_state(small_recorded_run):
    # the drive check of the bag tools must see what it is there to see: on the recorded
    # leg, one command changed to one neither the policy's nor the one before it, and one
    # state moved
    from cst_ros import bag_evaluate
    from cst_ros.bag_drive import leg_policy, leg_trajectory, read_drives, step_checks

    drive, joint_states, latest = read_drives(small_recorded_run["bag"])
    setup, _ = bag_evaluate.build_setup(bag_evaluate.read_run(small_recorded_run["bag"])[0])
    leg = drive["legs"][-1]
    states, applied = leg_trajectory(setup.target, leg, joint_states)
    policy = leg_policy(setup, leg, latest)
    clean = step_checks(setup.target, policy, states, applied)
    assert clean["replay_difference"] == 0.0 and clean["unexplained"] == 0, clean
    t = 5
    wanted = policy.predict(states[t : t + 1])[0]
    wrong = next(a for a in setup.target.actions if a not in (applied[t - 1], wanted))
    changed = applied.copy()
    changed[t] = wrong
    found = step_checks(setup.target, policy, states, changed)
    assert found["unexplained"] == 1 and found["replay_difference"] > 0, found
    moved = states.copy()
    moved[t + 1] += 1e-9
    assert step_checks(setup.target, policy, moved, applied)["replay_difference"] > 0


# -- Ctrl-C in the middle of a drive: the bag is still proven complete ----------------
def test_ctrl_c_during_a_drive_leaves_a_complete_bag(tmp_path):
    # issue 28 F6: the controller's last command went out after its final sent counts,
    # from a hidden node the bag check did not know: "recorded 49, more than the 48
    # reported sent". Interrupted a second into the first leg (200 steps at 5 Hz)
    import signal
    import subprocess
    import sys
    import time

    from cst_ros.ros.supervisor import pick_domain_id

    params = small_params(0, 200, fvi_samples=300, n_starts=20, max_outer=2)
    cfg = write_params(tmp_path / "p.yaml", params)
    proc = subprocess.Popen(
        [sys.executable, "-m", "cst_ros.cli", "launch", cfg, "--name", "int", "--verbose"]
        + ["--domain-id", str(pick_domain_id()), "--drive-steps", "200"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    out = Lines()
    reader = threading.Thread(target=lambda: [out.write(ln) for ln in proc.stdout], daemon=True)
    reader.start()
    try:
        # the pi_tr leg under way: commands flow when Ctrl-C comes
        assert out.wait_line("controller", "drive: up to 200 steps", timeout=120), out.text()
        time.sleep(1.0)  # not a wait for readiness: 5 steps into a 40 s leg
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 130, out.text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
        reader.join(10)
    text = out.text()
    assert "NOT PROVEN COMPLETE" not in text, text[-3000:]
    bag = tmp_path / "runs" / "int" / "int.mcap"
    check = subprocess.run(
        [sys.executable, "-m", "cst_ros.cli", "bag", "check", str(bag)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert check.returncode == 0, check.stdout + check.stderr
    assert "complete: 0 lost" in check.stdout
    from cst_ros.bag.counts import check as bag_check

    commands = bag_check(bag)["topics"]["/target/commands"]
    assert commands["sent"] == commands["recorded"] > 0, commands


# -- the acting policy changed at run time with the real `ros2 param set` --------------
def _ros2(domain, tmp_path, *args, timeout=20):
    import subprocess

    from common_helpers import ros2cli_env, ros2cli_venv

    venv = ros2cli_venv()
    env = ros2cli_env(venv, tmp_path, domain) | {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    return subprocess.run(
        [str(venv / "bin" / "ros2"), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_the_policy_is_set_at_run_time_with_ros2_param_set(controller, tmp_path):
    import time

    from common_helpers import ros2cli_venv

    ros2cli_venv()  # a skip with its reason before any node starts
    start, plant, out, sup = controller
    start(policy="pi_tr")
    domain = sup.domain_id
    msg = pi_tr_msg(actions=(10.0, -10.0, 0.0))
    plant.pi_tr.publish(msg)
    plant.fvi("/target/fvi_transfer", PSI, 5.0)  # latched: not used while pi_tr acts
    assert out.wait_line("controller", "policy: none -> pi_tr")
    plant.state(STATES[0])
    assert plant.wait_commands(1) == [[float(_local_pi_tr(msg).predict(np.array([STATES[0]]))[0])]]
    node = "/target/controller"

    def param(*args):
        deadline = time.monotonic() + 20
        while True:  # the daemon may not list the node (or its services) yet
            res = _ros2(domain, tmp_path, "param", *args)
            if "Node not found" not in res.stdout + res.stderr or time.monotonic() > deadline:
                return res

    try:
        res = param("set", node, "policy", "fvi:/target/fvi_transfer")
        assert "Set parameter successful" in res.stdout, res.stdout + res.stderr
        assert out.wait_line("controller", "policy parameter: pi_tr -> fvi:/target/fvi_transfer")
        assert out.wait_line("controller", "policy: none -> fvi:/target/fvi_transfer (score 5)"), (
            out.text()
        )
        # between two states: the next state's command is the new policy's
        plant.state(STATES[1])
        cmds = plant.wait_commands(2)
        assert cmds[1] == [_greedy_action(PSI, STATES[1])], cmds
        bad = param("set", node, "policy", "fastest")
        said = bad.stdout + bad.stderr
        assert "Setting parameter failed" in said and "policy: expected 'best'" in said, said
        missing = tmp_path / "no_such_policy.json"
        gone = param("set", node, "policy", f"file:{missing}")
        said = gone.stdout + gone.stderr
        assert "Setting parameter failed" in said and str(missing) in said, said
        got = param("get", node, "policy").stdout
        assert "fvi:/target/fvi_transfer" in got, got
        plant.state(STATES[2])
        assert plant.wait_commands(3)[2] == [_greedy_action(PSI, STATES[2])]
        assert sup.processes["controller"].poll() is None
    finally:
        _ros2(domain, tmp_path, "daemon", "stop")


# -- a policy file: drives without the learning graph; another task's file is refused ---
def _policy_file(path, experiment, psi):
    from cst_ros.core import policy_file as pf

    config = ExperimentConfig.from_yaml(config_path(experiment))
    system = make_system(**config.target.system)
    path.parent.mkdir(exist_ok=True)
    desc = system.describe()
    desc.update(role="target", subspace=list(config.target.subspace), features="quadratic")
    pf.save_policy(path, pf.from_psi("/target/fvi_transfer", "quadratic", psi, 0.8, desc))
    return path


def test_a_policy_file_drives_and_one_of_another_task_is_refused(controller, tmp_path):
    import shutil
    import subprocess

    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    made = _policy_file(tmp_path / "made" / "arm.json", "mass_spring", PSI)
    moved = tmp_path / "elsewhere" / "arm.json"  # as a user copies it to the robot
    moved.parent.mkdir()
    shutil.copy(made, moved)
    other = _policy_file(tmp_path / "cartpole.json", "pendulum_cartpole", np.zeros(9))
    start, plant, out, sup = controller
    start(policy=f"file:{moved}")
    assert out.wait_line("controller", f"policy: none -> file:{moved}")
    plant.state(STATES[0])  # no /pi_tr, no FVI node: the file alone
    assert plant.wait_commands(1) == [[_greedy_action(PSI, STATES[0])]]
    # at run time: refused by the parameter callback with its reason, the file keeps acting
    client = plant.bg.node.create_client(SetParameters, "/target/controller/set_parameters")
    assert client.wait_for_service(timeout_sec=10)
    value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=f"file:{other}")
    future = client.call_async(
        SetParameters.Request(parameters=[Parameter(name="policy", value=value)])
    )
    wait_for(future.done, 10, "the set_parameters reply")
    result = future.result().results[0]
    assert not result.successful and "was made for task cartpole" in result.reason, result
    plant.state(STATES[1])
    assert plant.wait_commands(2)[1] == [_greedy_action(PSI, STATES[1])]
    # at start: one line, exit code 1
    params = tmp_path / "p.yaml"
    cmd = node_command(
        "controller_node", "/target", "controller2", str(params), {"policy": f"file:{other}"}
    )
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=sup.env)
    said = proc.stdout + proc.stderr
    assert proc.returncode == 1 and "was made for task cartpole" in said, said
    assert "Traceback" not in said
