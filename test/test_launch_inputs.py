"""`cst-ros launch` refuses bad input with one line before it starts any process (issue 17):
a misspelt key (with the key it was probably meant to be), broken or empty YAML, a bad
value, a ROS_DOMAIN_ID out of range or not a number, and a sample count that cannot fit
in this machine's memory."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cst_ros.core.config import load_parameters

CLI = [sys.executable, "-m", "cst_ros.cli", "launch"]


def _file(tmp_path: Path, change=None, text: str | None = None) -> str:
    path = tmp_path / "exp.yaml"
    if text is not None:
        path.write_text(text)
        return str(path)
    params = load_parameters("mass_spring")
    if change:
        change(params)
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    return str(path)


def _typo(p):
    p["mapping"]["betta1"] = p["mapping"].pop("beta1")


def _bad_value(p):
    p["mapping"]["beta1"] = -1.0


def _rbf(p):
    # 2401 features: 138 GiB for the three target FVI nodes at the double mass's sample
    # limit, n = 200000 (5 actions), beyond any machine this runs on
    p["target"]["features"] = "rbf7"


def _unembeddable(p):
    # an angle paired with a position (issue 28, F10): a KD-tree traceback in the mapper
    p["source"]["system"] = {"kind": "inverted_pendulum"}
    p["source"]["subspace"] = ["theta", "omega"]
    p["target"]["system"] = {"kind": "cartpole"}
    p["target"]["subspace"] = ["x", "xdot"]


CASES = {
    "misspelt key": (
        dict(change=_typo),
        [],
        {},
        ["unknown parameter(s) ['mapping.betta1']", "did you mean 'mapping.beta1'"],
    ),
    "broken yaml": (
        dict(text="/**:\n  ros__parameters: [1,\n"),
        [],
        {},
        ["not valid YAML", "line 3, column 1"],
    ),
    "empty yaml": (dict(text=""), [], {}, ["no ros__parameters"]),
    "bad value": (
        dict(change=_bad_value),
        [],
        {},
        ["parameter 'mapping.beta1': -1.0 out of range"],
    ),
    "domain 300": (
        dict(),
        [],
        {"ROS_DOMAIN_ID": "300"},
        ["ROS_DOMAIN_ID=300: expected an integer"],
    ),
    "domain abc": (dict(), [], {"ROS_DOMAIN_ID": "abc"}, ["ROS_DOMAIN_ID='abc'"]),
    "domain -1": (dict(), [], {"ROS_DOMAIN_ID": "-1"}, ["ROS_DOMAIN_ID=-1", "domain 0, shared"]),
    "samples beyond memory": (
        dict(change=_rbf),
        # --no-record: the bag's disk check comes first and depends on the free space of
        # the test machine's disk, not on its memory
        ["--samples", "200000", "--no-record"],
        {},
        ["samples=200000: at most", "the three target FVI nodes need at least", "available here"],
    ),
    # issue 28, F4: inside the old range [1, 10^7], a batch layout error after 13 s and 6.6 GB
    "samples beyond the sample limit": (
        dict(),
        ["--samples", "5000000", "--no-record"],
        {},
        ["--samples 5000000", "out of range [1, 500000]", "holds at most 1000000 rows"],
    ),
    "samples beyond the task's limit": (
        dict(),
        ["--samples", "300000", "--no-record"],
        {},
        ["samples=300000: at most 200000 for this target task", "under each of its 5 actions"],
    ),
    "unembeddable subspace": (
        dict(change=_unembeddable),
        [],
        {},
        ["parameter 'target.subspace'", "'theta' (an angle, rad)", "'x' (not an angle, m)"],
    ),
}


@pytest.mark.parametrize("case", CASES, ids=list(CASES))
def test_bad_input_is_one_line_before_any_process_starts(tmp_path, case):
    file_kw, args, env_change, needles = CASES[case]
    env = {k: v for k, v in os.environ.items() if k != "ROS_DOMAIN_ID"}
    env.update(env_change)
    proc = subprocess.run(
        CLI + [_file(tmp_path, **file_kw), *args],  # not --quiet: a started process says so
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cst-ros launch: error: "), proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    assert "started pid" not in proc.stdout and "Traceback" not in proc.stderr
    assert not (tmp_path / "runs").exists()  # no bag, nothing recorded


def test_a_node_option_in_the_file_is_not_an_unknown_key(tmp_path):
    # batch_size is the simulator's own parameter: the file may set it for the nodes
    path = _file(tmp_path, change=lambda p: p.update(batch_size=100, mapping={"betta1": 1}))
    proc = subprocess.run(CLI + [path], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "'mapping.betta1'" in proc.stderr and "batch_size" not in proc.stderr


@pytest.mark.parametrize("module", ["simulator_node", "mapper_node", "transfer_node", "fvi_node"])
def test_a_misspelt_p_override_stops_a_node_with_one_line(tmp_path, module):
    # every node gets the whole experiment file, so a name counts if any node has it
    fatal = _refused_start(
        tmp_path,
        [sys.executable, "-m", f"cst_ros.nodes.{module}", "--ros-args"]
        + ["--params-file", str(Path(_file(tmp_path)))]
        + ["-p", "mapping.beta:=0.5", "-p", "batch_size:=100"],
    )
    assert "unknown parameter(s) ['mapping.beta']" in fatal
    assert "did you mean 'mapping.beta1'" in fatal and "batch_size" not in fatal


def _refused_start(tmp_path, cmd):
    """The one 'cannot start' line of a node that must refuse to start (rc 1)."""
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
    fatal = [ln for ln in proc.stderr.splitlines() if "cannot start" in ln]
    assert len(fatal) == 1 and "Traceback" not in proc.stderr, proc.stderr
    return fatal[0]


@pytest.mark.parametrize(
    "override, needles",
    [
        # issue 28, F2: a typo under <role>.system.* started the node normally
        (
            "target.system.mas1:=2.0",
            ["['target.system.mas1']", "did you mean 'target.system.mass1'"],
        ),
        (
            "target.system.stifness1:=2.0",
            ["['target.system.stifness1']", "did you mean 'target.system.stiffness1'"],
        ),
        # beside a params file rcl kept the file's 1.0 and dropped the string
        ("target.system.mass2:=heavy", ["parameter 'target.system.mass2': expected float"]),
        # a float for an int: rcl kept the file's 1000
        ("samples:=1500.0", ["parameter 'samples': expected int, got 1500.0"]),
        # issue 28, F4: the nodes hold the same sample limit (5 actions: 200000)
        ("samples:=300000", ["samples=300000: at most 200000 for this target task"]),
    ],
)
def test_a_bad_p_of_a_node_beside_its_params_file_is_one_fatal_line(tmp_path, override, needles):
    fatal = _refused_start(
        tmp_path,
        [*CLI[:-1], "run", "simulator_node", "--ros-args", "-r", "__ns:=/target"]
        + ["--params-file", str(Path(_file(tmp_path))), "-p", "role:=target", "-p", override],
    )
    assert "[FATAL]" in fatal
    for needle in needles:
        assert needle in fatal, fatal
