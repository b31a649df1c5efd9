"""`cst-ros task check / new`: one line per check, the failing part named, and a template
that passes the check and runs `cst-ros table1` as written from a fresh directory."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cst_ros import cli
from cst_ros.task_cli import check_kind, class_name, write_task

BROKEN = textwrap.dedent(
    """
    import numpy as np
    from cst_ros.core.systems import System


    class Good(System):
        state_names = ("p", "v")
        state_units = ("m", "m/s")
        joints = (("slider", "p", "v"),)
        actuated_joint = "slider"
        gain = 1.0

        def __init__(self, actions=(-1.0, 1.0), dt=0.1, substeps=2,
                     state_low=(-1.0, -1.0), state_high=(1.0, 1.0)):
            super().__init__(actions, dt, substeps, state_low, state_high)

        def derivatives(self, x, u):
            return np.stack([x[1], self.gain * u - x[0]])

        def reward(self, states):
            return -np.abs(np.asarray(states)[:, 0])


    class NoReward(Good):
        reward = System.reward


    class BadJoint(Good):
        joints = (("slider", "p", "speed"),)


    class Explodes(Good):
        gain = 1e5  # a unit error: the successors leave the box by far


    class NanReward(Good):
        def reward(self, states):  # NaN near one end: the contract's two states miss it
            p = np.asarray(states)[:, 0]
            return np.where(p > 0.8, np.nan, -np.abs(p))
    """
)


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    (tmp_path / "broken_tasks.py").write_text(BROKEN)
    monkeypatch.syspath_prepend(str(tmp_path))
    return "broken_tasks"


def statuses(kind):
    return {c.name: c.status for c in check_kind(kind, samples=200)}


@pytest.mark.parametrize(
    "kind",
    ["single_mass", "double_mass", "inverted_pendulum", "cartpole", "gymnasium:Pendulum-v1"],
)
def test_the_shipped_tasks_pass(kind):
    got = statuses(kind)
    assert set(got) == {
        "contract",
        "joint view",
        "units",
        "description",
        "step",
        "reward",
        "timing",
    }
    assert "FAIL" not in got.values(), got


@pytest.mark.parametrize(
    "cls, failing",
    [
        ("NoReward", {"contract", "reward"}),
        ("BadJoint", {"joint view"}),
        ("Explodes", {"step"}),
        ("NanReward", {"reward"}),
    ],
)
def test_each_broken_part_fails_its_own_line(plugin, cls, failing):
    assert "FAIL" not in statuses(f"{plugin}:Good").values()
    got = statuses(f"{plugin}:{cls}")
    assert {name for name, status in got.items() if status == "FAIL"} == failing, got


def test_a_failed_check_exits_1_with_one_error_line(plugin, capsys):
    assert cli.main(["task", "check", f"{plugin}:Explodes"]) == 1
    out, err = capsys.readouterr()
    assert "FAIL  step" in out and "box width(s)" in out
    assert (
        err
        == f"cst-ros task check: error: {plugin}:Explodes: a check failed (the FAIL lines above)\n"
    )
    assert cli.main(["task", "check", "no_such_kind"]) == 1
    assert "FAIL  kind         unknown system kind 'no_such_kind'" in capsys.readouterr().out


def test_set_builds_the_kind_with_its_parameters(capsys):
    assert cli.main(["task", "check", "cartpole", "--set", "actions=[-5.0, 0.0, 5.0]"]) == 0
    assert "force [N] in [-5.0, 0.0, 5.0]" in capsys.readouterr().out
    assert cli.main(["task", "check", "cartpole", "--set", "pole_mass=-1"]) == 1
    assert "FAIL  build" in capsys.readouterr().out


def test_a_new_task_needs_a_free_module_name(tmp_path):
    assert class_name("my_arm") == "MyArm"
    for name, message in [
        ("My-Arm", "not a lower-case Python module name"),
        ("class", "not a lower-case Python module name"),
        ("cartpole", "already a system kind"),
        ("numpy", "an importable module already"),
    ]:
        with pytest.raises(ValueError, match=message):
            write_task(name, tmp_path)
    write_task("arm", tmp_path)
    with pytest.raises(ValueError, match="exists already"):
        write_task("arm", tmp_path)


def test_a_new_task_passes_check_and_runs_table1_from_any_directory(tmp_path):
    exe = Path(sys.executable).with_name("cst-ros")  # the console script: no cwd on sys.path
    home, elsewhere = tmp_path / "project", tmp_path / "elsewhere"
    home.mkdir()
    elsewhere.mkdir()
    env = {**os.environ, "CST_ROS_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("PYTHONPATH", None)

    def cst_ros(*args, cwd):
        return subprocess.run(
            [str(exe), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
        )

    made = cst_ros("task", "new", "my_arm", cwd=home)
    assert made.returncode == 0, made.stderr
    assert "cst-ros table1 --experiment my_arm/my_arm.yaml --seeds 2" in made.stdout
    experiment = str(home / "my_arm" / "my_arm.yaml")
    checked = cst_ros("task", "check", experiment, cwd=elsewhere)
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert "target my_arm:MyArm:" in checked.stdout and "FAIL" not in checked.stdout
    # two spawned grid workers import the task from the experiment file's folder too
    table = cst_ros(
        "table1", "--experiment", experiment, "--seeds", "2", "--samples", "300",
        "--workers", "2", "--quiet", "--json", "t.json", cwd=elsewhere,
    )  # fmt: skip
    assert table.returncode == 0, table.stderr[-3000:]
    assert "my_arm  (2 seeds" in table.stdout
    assert (elsewhere / "t.json").exists()


def test_a_module_beside_an_experiment_file_is_found_only_where_nothing_else_is(
    tmp_path, monkeypatch
):
    from cst_ros.core.tasks import import_from_folder

    monkeypatch.setattr(sys, "path", list(sys.path))
    # setenv first: delenv of an unset variable records nothing to undo, and the test's
    # PYTHONPATH would leak into every later subprocess of this worker
    monkeypatch.setenv("PYTHONPATH", "")
    monkeypatch.delenv("PYTHONPATH")
    (tmp_path / "json.py").write_text("raise SystemExit('shadowed')\n")
    (tmp_path / "beside_task.py").write_text("")
    assert not import_from_folder("json:JSONDecoder", tmp_path)  # the importable one wins
    assert not import_from_folder("elsewhere_task:Task", tmp_path)  # not in the folder
    assert not import_from_folder("gymnasium:CartPole-v1", tmp_path)
    assert import_from_folder("beside_task:Task", tmp_path)
    assert sys.path[0] == str(tmp_path) and os.environ["PYTHONPATH"] == str(tmp_path)
    assert not import_from_folder("beside_task:Task", tmp_path)  # once
