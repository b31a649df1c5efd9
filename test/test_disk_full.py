"""A full disk under runs/ (issue 17): refused before the start when the bag cannot fit,
and a disk that fills up during the run ends the launch within seconds with one line that
names the path and the disk, no traceback and no 0-byte file.  The disk is a small tmpfs
mounted for the test (root with mount rights; skipped with the reason otherwise)."""

import os
import subprocess
import sys
import time
import uuid

import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

CLI = [sys.executable, "-m", "cst_ros.cli", "launch"]


@pytest.fixture()
def small_disk(tmp_path, request):
    def mount(megabytes):
        where = tmp_path / f"disk_{uuid.uuid4().hex[:6]}"
        where.mkdir()
        done = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={megabytes}m", "tmpfs", str(where)],
            capture_output=True,
            text=True,
        )
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip() or done.returncode}")
        request.addfinalizer(lambda: subprocess.run(["umount", "-l", str(where)]))
        return where

    return mount


def test_a_disk_too_small_for_the_bag_is_refused_before_the_start(small_disk):
    disk = small_disk(3)
    proc = subprocess.run(
        CLI + ["mass_spring"], cwd=disk, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "runs/: the bag needs about 13 MB" in lines[0], proc.stderr
    assert f"the disk of {disk}:" in lines[0] and "started pid" not in proc.stdout
    assert not (disk / "runs").exists() or not any((disk / "runs").rglob("*"))


def test_a_disk_that_fills_up_during_the_run_ends_it_with_one_line(small_disk):
    disk = small_disk(20)
    proc = subprocess.Popen(
        CLI + ["mass_spring", "--name", "full", "--verbose", "--json", "runs/full/result.json"],
        cwd=disk,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines, filled = [], None
    try:
        for line in proc.stdout:
            lines.append(line)
            if filled is None and "Recording to" in line:
                st = os.statvfs(disk)  # all but 300 kB: the first chunks fill it
                with open(disk / "filler", "wb") as f:
                    f.write(b"\0" * (st.f_bavail * st.f_frsize - 300_000))
                filled = time.monotonic()
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    out = "".join(lines)
    assert filled is not None and proc.returncode == 1, out[-3000:]
    errors = [ln for ln in lines if ln.startswith("cst-ros launch: error:")]
    assert len(errors) == 1, out[-3000:]
    assert "bag_recorder (pid" in errors[0] and "No space left on device" in errors[0]
    assert "runs/full/full.mcap" in errors[0] and f"the disk of {disk}:" in errors[0]
    assert "Traceback" not in out, out[-3000:]
    left = [p for p in (disk / "runs" / "full").iterdir() if p.stat().st_size == 0]
    assert not left, left  # no 0-byte (partial) files
    assert (disk / "runs" / "full" / "full.mcap").stat().st_size > 0  # the cut bag stays
