"""Tasks no one in cst_ros wrote, end to end: the out-of-tree example package (installed by
pip into a temporary prefix, found by its entry point) and a gymnasium kind, each through
the library (`cst-ros table1`), the node graph (a real `cst-ros launch` of an experiment
file) and `cst-ros bag evaluate` of the bag that run recorded."""

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import numpy as np
import pytest
import yaml
from common_helpers import pip_install_prefix

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "cst_ros_dcmotor"
CLI = [sys.executable, "-m", "cst_ros.cli"]


@pytest.fixture(scope="module")
def example_env(tmp_path_factory):
    """The environment of a user who pip-installed the example package next to cst_ros."""
    work = tmp_path_factory.mktemp("example")
    src = work / "src"
    # a copy: building in place would leave build/ and *.egg-info in the checkout
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info"))
    done = pip_install_prefix(src, work / "prefix", work)
    assert done.returncode == 0, done.stdout + done.stderr
    purelib = sysconfig.get_path("purelib", vars={"base": str(work / "prefix")})
    assert (Path(purelib) / "cst_ros_dcmotor").is_dir(), purelib
    env = {k: v for k, v in os.environ.items() if k != "CST_ROS_NETWORK"}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (purelib, env.get("PYTHONPATH")) if p)
    return {"dir": work, "env": env}


def _small(path: Path, out: Path, **sizes) -> Path:
    """A copy of the experiment file ``path`` with small sizes (a test-sized run)."""
    doc = yaml.safe_load(path.read_text())
    p = doc["/**"]["ros__parameters"]
    p["samples"] = sizes.get("samples", 200)
    p["source"]["fvi_samples"] = sizes.get("fvi_samples", 600)
    p["evaluation"]["n_starts"] = sizes.get("n_starts", 40)
    p["evaluation"]["monitor_starts"] = sizes.get("monitor_starts", 20)
    p["fvi"]["max_outer"] = sizes.get("max_outer", 3)
    out.write_text(yaml.safe_dump(doc))
    return out


def test_the_example_package_runs_through_the_library(example_env, tmp_path):
    cfg = _small(EXAMPLE / "pendulum_dcmotor.yaml", tmp_path / "dcmotor.yaml")
    out = tmp_path / "rows.json"
    proc = subprocess.run(
        CLI
        + ["table1", "--experiment", str(cfg), "--seeds", "1", "--samples", "200"]
        + ["--workers", "1", "--quiet", "--json", str(out)],
        env=example_env["env"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    rows = json.loads(out.read_text())["rows"]
    assert {r["arm"] for r in rows} >= {"transfer", "no_transfer", "uniform"}
    assert {r["experiment"] for r in rows} == {"pendulum_dcmotor"}


def test_without_the_install_the_entry_point_kind_is_unknown(tmp_path):
    # the kind comes from the installed package, not from the file that names it
    cfg = _small(EXAMPLE / "pendulum_dcmotor.yaml", tmp_path / "dcmotor.yaml")
    proc = subprocess.run(
        CLI + ["table1", "--experiment", str(cfg), "--seeds", "1", "--samples", "200"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "unknown system kind 'dc_motor_pendulum'" in proc.stderr
    assert "Traceback" not in proc.stderr


def _launch_and_evaluate(cfg: Path, work: Path, env: dict, *extra: str) -> tuple[dict, dict]:
    """A recorded `cst-ros launch` of ``cfg`` (``extra`` arguments, e.g. a drive), then
    `cst-ros bag evaluate` of its bag."""
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    from cst_ros.ros.supervisor import pick_domain_id

    result = work / "result.json"
    proc = subprocess.run(
        CLI
        + ["launch", str(cfg), "--name", "run", "--quiet", "--timeout", "240"]
        + ["--domain-id", str(pick_domain_id()), "--json", str(result), *extra],
        env=env,
        cwd=work,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-3000:]
    report = work / "eval.json"
    ev = subprocess.run(
        CLI
        + ["bag", "evaluate", str(work / "runs" / "run" / "run.mcap")]
        + ["--fresh-starts", "20", "--json", str(report)],
        env=env,
        cwd=work,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert ev.returncode == 0, ev.stdout[-4000:] + ev.stderr[-3000:]
    return json.loads(result.read_text()), json.loads(report.read_text())


def _both_legs(drive: dict) -> list[dict]:
    """The drive's two legs (pi_tr, then the best policy), from one start, none refused."""
    legs = drive["legs"]
    assert [leg["policy"] for leg in legs][:1] == ["pi_tr"] and len(legs) == 2, drive
    assert legs[0]["start"] == legs[1]["start"], drive
    for leg in legs:
        assert leg["refused"] == {"view": 0, "stamp": 0, "box": 0, "action": 0}, leg
        assert leg["not_commanded"] == 0, leg
    return legs


def test_the_example_package_runs_through_the_node_graph(example_env, tmp_path):
    cfg = _small(EXAMPLE / "pendulum_dcmotor.yaml", tmp_path / "dcmotor.yaml")
    result, report = _launch_and_evaluate(cfg, tmp_path, example_env["env"], "--drive-steps", "10")
    assert {a["arm"] for a in result["arms"]} == {"transfer", "no_transfer", "uniform"}
    # issue 28 F1: the drive commands from states whose current is derived, never made up
    for leg in _both_legs(result["closed_loop"]):
        assert leg["steps"] == 10 and all(np.all(np.isfinite(s)) for s in leg["states"]), leg
    assert report["experiment"] == "pendulum_dcmotor"
    # every recorded model rebuilt offline from the bag, the plugin's system included
    assert report["mismatches"] == []
    assert {"chi training set", "pi_tr pairs", "transfer Psi"} <= set(report["checks"])


def test_a_gymnasium_kind_runs_through_the_node_graph(tmp_path):
    # 2 rounds keep it short: the monitor is up to 500 env steps per start and round
    cfg = _small(
        REPO / "config" / "pendulum_gym_cartpole.yaml", tmp_path / "gym.yaml", max_outer=2
    )
    env = {k: v for k, v in os.environ.items() if k != "CST_ROS_NETWORK"}
    # issue 28 F8: an episodic task drives whole episodes, whatever length is asked for
    result, report = _launch_and_evaluate(cfg, tmp_path, env, "--drive-steps", "1")
    assert {a["arm"] for a in result["arms"]} == {"transfer", "no_transfer", "uniform"}
    for leg in _both_legs(result["closed_loop"]):
        assert leg["planned_steps"] == 500, leg  # CartPole-v1's own truncation
        end = leg["episode_end"]
        assert end == "terminal" or (end == "truncated" and leg["steps"] == 500), leg
    assert report["experiment"] == "pendulum_gym_cartpole"
    assert report["score_metric"] == "return"  # the env's episode return
    assert report["mismatches"] == []
    assert {"chi training set", "pi_tr pairs", "transfer Psi"} <= set(report["checks"])
