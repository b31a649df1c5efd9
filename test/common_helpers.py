"""Helpers shared by the test modules that start processes or build small parameter sets.

Not a conftest: imported by name (pytest puts test/ on sys.path).

- :class:`Lines`: the supervisor's :class:`cst_ros.ros.supervisor.LineBuffer` with a
  process's lines: a test waits for a line to appear instead of sleeping.
- :func:`small_params`: the mass-spring parameters, made small enough for a test graph.
- :func:`tiny_config`: such parameters written as a ROS parameter file.
- :func:`pip_install_prefix`: a (non-editable) install of the package into a prefix.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import yaml

from cst_ros.core.config import load_parameters
from cst_ros.ros.supervisor import LineBuffer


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
