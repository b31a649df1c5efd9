"""One convention for every `cst-ros` verb (docs/cli.md): a failure is one line
``cst-ros <verb>[ <sub>]: error: ...`` on stderr and exit code 1, a wrong command line exit
code 2, Ctrl-C 130, and ``--help`` exits 0 having started nothing (also a node's)."""

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from cst_ros import cli

CLI = [sys.executable, "-m", "cst_ros.cli"]
BIN = Path(sys.executable).parent


def _files(tmp_path):
    from cst_ros.bag.writer import BagWriter

    (tmp_path / "empty.mcap").write_bytes(b"")
    with BagWriter(tmp_path / "plain.mcap"):  # a valid bag without a run in it
        pass
    (tmp_path / "bad.yaml").write_text(
        "/**:\n  ros__parameters:\n    experiment: bad\n    fvi:\n      max_outr: 3\n"
    )
    (tmp_path / "taken.mcap").write_bytes(b"")


# (arguments, exit code, the program named at the start of the last stderr line)
FAILURES = [
    (["nope"], 2, "cst-ros"),
    (["table1", "--experiment", "triple_mass"], 1, "cst-ros table1"),
    (["table1", "--seeds", "0"], 2, "cst-ros table1"),
    (["speedup", "--experiment", "bad.yaml"], 1, "cst-ros speedup"),
    (["speedup", "--points", "0"], 2, "cst-ros speedup"),
    (["launch", "bad.yaml"], 1, "cst-ros launch"),
    (["launch", "--drive", "-1"], 2, "cst-ros launch"),
    (["run", "nope_node"], 2, "cst-ros run"),
    (["run", "--network", "wifi", "mapper_node"], 2, "cst-ros run"),
    (["bag", "info", "empty.mcap"], 1, "cst-ros bag info"),
    (["bag", "info", "missing.mcap"], 1, "cst-ros bag info"),
    (["bag", "check", "empty.mcap"], 1, "cst-ros bag check"),
    (["bag", "play", "missing.mcap"], 1, "cst-ros bag play"),
    (["bag", "record", "-o", "taken.mcap"], 1, "cst-ros bag record"),
    (["bag", "recover", "missing.mcap", "out.mcap"], 1, "cst-ros bag recover"),
    (["bag", "evaluate", "plain.mcap"], 1, "cst-ros bag evaluate"),
    (["bag", "evaluate", "plain.mcap", "--fresh-starts", "0"], 2, "cst-ros bag evaluate"),
    (["bag", "plot", "plain.mcap"], 1, "cst-ros bag plot"),
    (["bag", "nope"], 2, "cst-ros bag"),
]


@pytest.mark.parametrize("argv, code, prog", FAILURES, ids=[" ".join(f[0]) for f in FAILURES])
def test_every_verb_fails_in_one_line_with_its_exit_code(tmp_path, argv, code, prog):
    _files(tmp_path)
    proc = subprocess.run(CLI + argv, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    last = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else ""
    assert proc.returncode == code, proc.stderr
    assert last.startswith(f"{prog}: error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    if code == 1:  # a failure is one line, not a usage text
        assert proc.stderr.strip().count("\n") == 0 or "usage:" not in proc.stderr


def test_a_verb_that_fails_or_is_interrupted_gets_one_line_and_its_code(capsys):
    def interrupted():
        raise KeyboardInterrupt

    def broken():
        raise cli.CommandError("no such bag:\n  x.mcap")

    assert cli.run_command("cst-ros x", interrupted) == cli.EXIT_INTERRUPTED == 130
    assert capsys.readouterr().err == "cst-ros x: interrupted\n"
    assert cli.run_command("cst-ros x y", broken) == cli.EXIT_ERROR == 1
    assert capsys.readouterr().err == "cst-ros x y: error: no such bag: x.mcap\n"
    assert cli.run_command("cst-ros x", lambda: open("/nonexistent/x")) == 1
    assert "cst-ros x: error: FileNotFoundError: " in capsys.readouterr().err
    with pytest.raises(ZeroDivisionError):  # a bug keeps its traceback
        cli.run_command("cst-ros x", lambda: 1 / 0)


def test_the_top_level_help_names_every_verb_and_sub_command():
    import importlib

    proc = subprocess.run(CLI + ["--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0
    for name, (module, _) in cli.COMMANDS.items():
        line = next(ln for ln in proc.stdout.splitlines() if ln.startswith(f"  {name} "))
        for sub in getattr(importlib.import_module(module), "SUBCOMMANDS", {}):
            assert sub in line, (name, sub)  # e.g. bag check, bag plot


def test_launch_help_points_to_the_networking_page():
    proc = subprocess.run(CLI + ["launch", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0
    assert "docs/networking.md" in proc.stdout and "README" not in proc.stdout


@pytest.mark.parametrize(
    "argv",
    [
        CLI + ["run", "controller_node", "--help"],
        [str(BIN / "controller_node"), "--help"],  # what `ros2 run cst_ros controller_node` runs
        CLI + ["run", "fvi_node", "-h", "--ros-args", "-p", "mode:=transfer"],
        CLI + ["run", "bag_recorder", "--help"],
    ],
    ids=["cst-ros run", "console script", "-h before --ros-args", "bag_recorder"],
)
def test_a_node_help_prints_its_parameters_and_starts_nothing(tmp_path, argv):
    from cst_ros.nodes.options import ControllerOptions, FviOptions

    proc = subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: ")
    assert "[INFO]" not in proc.stdout + proc.stderr  # no node came up
    assert not (tmp_path / "runs").exists()  # the recorder recorded nothing
    node = next(a for a in argv if a.endswith(("_node", "bag_recorder"))).rsplit("/", 1)[-1]
    options = {"controller_node": ControllerOptions, "fvi_node": FviOptions}.get(node)
    if options is None:
        assert "include" in proc.stdout and "flush_interval" in proc.stdout
        return
    for f in dataclasses.fields(options):  # every parameter, with its default
        default = list(f.default) if isinstance(f.default, tuple) else f.default
        assert f"  {f.name} (" in proc.stdout and f"default {default!r}" in proc.stdout
    assert "  mapping.beta1 (double, default 0.9, > 0)" in proc.stdout
    assert "[subspace units]" in proc.stdout
