"""`cst-ros policy export / show` on the shared recorded run (test/conftest.py): every
learned policy leaves the graph as a file that acts as the controller's, bit for bit."""

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from cst_ros import bag_evaluate, cli  # noqa: E402
from cst_ros.bag_drive import leg_policy, leg_trajectory, read_drives, step_checks  # noqa: E402
from cst_ros.core import policy_file as pf  # noqa: E402
from cst_ros.policy_cli import export_policy  # noqa: E402

POLICIES = ["pi_tr", "fvi:/target/fvi_transfer", "fvi:/target/fvi_no_transfer", "best"]


@pytest.fixture(scope="module")
def run(small_recorded_run):
    bag = small_recorded_run["bag"]
    latest, _ = bag_evaluate.read_run(bag, transitions=False)
    setup, _desc = bag_evaluate.build_setup(latest)
    drive, joint_states, recorded = read_drives(bag)
    return bag, setup, drive, joint_states, recorded


def test_every_policy_of_a_run_leaves_it_and_acts_as_the_controllers(run, tmp_path):
    bag, setup, drive, joint_states, recorded = run
    target = setup.target
    states = target.sample_states(np.random.default_rng(11), 3000)
    far = tmp_path / "elsewhere"
    far.mkdir()
    names, files = {}, {}
    for policy in POLICIES:
        out = tmp_path / f"{policy.replace('/', '_').replace(':', '_')}.json"
        assert cli.main(["policy", "export", bag, "--out", str(out), "--policy", policy]) == 0
        moved = far / out.name  # a file copied to another folder needs nothing of the run
        shutil.copy(out, moved)
        loaded = pf.load_policy(moved)
        names[policy], files[loaded.name] = loaded.name, moved
        built = pf.build_policy(loaded, target)
        # the controller's rebuild of the same policy from the recorded messages
        graph = leg_policy(setup, {"policy": loaded.name}, recorded)
        assert built.predict(states).tobytes() == graph.predict(states).tobytes(), policy
        assert loaded.provenance["run_id"] and loaded.provenance["cst_ros"]
        assert (loaded.provenance["score"] is None) == (loaded.name == "pi_tr")
    assert names["pi_tr"] == "pi_tr" and names["fvi:/target/fvi_transfer"].endswith("transfer")
    # best is what the controller's best drove with, and it explains every recorded command
    legs = drive["legs"]
    assert names["best"] == legs[-1]["policy"]
    for leg in legs:
        policy = pf.build_policy(pf.load_policy(files[leg["policy"]]), target)
        traj, applied = leg_trajectory(target, leg, joint_states)
        checks = step_checks(target, policy, traj, applied)
        assert checks["unexplained"] == 0, leg["policy"]
        assert checks["late"] == leg.get("applied_late", 0), leg["policy"]


def test_show_says_what_a_file_is(run, tmp_path, capsys):
    bag = run[0]
    out = tmp_path / "best.json"
    assert cli.main(["policy", "export", bag, "--out", str(out)]) == 0
    assert cli.main(["policy", "show", str(out)]) == 0
    text = capsys.readouterr().out
    assert "task: double_mass (target): x1 [m], v1 [m/s], x2 [m], v2 [m/s]" in text
    assert "score: final-state reward" in text and "run_id run-" in text
    assert cli.main(["policy", "show", str(out), "--json"]) == 0
    header = json.loads(capsys.readouterr().out)
    assert header["format"] == pf.FORMAT and header["version"] == pf.VERSION
    assert header["kind"] == "greedy" and list(header["arrays"]) == ["psi"]


def test_what_a_bag_cannot_give_is_one_line(run, tmp_path, capsys, monkeypatch):
    bag = run[0]
    out = str(tmp_path / "p.json")
    cut = tmp_path / "cut.mcap"
    data = open(bag, "rb").read()
    cut.write_bytes(data[: len(data) // 3])
    cases = {
        "fvi:/target/nope": (bag, "the run has no policy 'fvi:/target/nope' (it has pi_tr, fvi:/"),
        "pi_tr": (str(cut), "cut.mcap is truncated"),
        "greedy": (bag, "policy: expected 'best', 'pi_tr' or 'fvi:<node>', got 'greedy'"),
    }
    for policy, (path, message) in cases.items():
        assert cli.main(["policy", "export", path, "--out", out, "--policy", policy]) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("cst-ros policy export: error: "), err
        assert message in err
    assert not (tmp_path / "p.json").exists()

    # a kind that would import a module: refused unless allowed, as bag evaluate does
    from std_msgs.msg import String

    latest, batches = bag_evaluate.read_run(bag, transitions=False)
    experiment = json.loads(latest[bag_evaluate.EXPERIMENT].data)
    experiment["parameters"]["target.system.kind"] = "planted_tasks:Arm"
    latest[bag_evaluate.EXPERIMENT] = String(data=json.dumps(experiment))
    monkeypatch.setattr(bag_evaluate, "read_run", lambda *a, **k: (latest, batches))
    with pytest.raises(ValueError, match="pass --allow-kind planted_tasks:Arm"):
        export_policy(bag, "pi_tr")
