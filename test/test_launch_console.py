"""What `cst-ros launch` shows (cst_ros.launch.console): routine node lines only in the
run folder's logs, everything else also on the console; --verbose shows all."""

import io

from cst_ros.launch.console import RunLog, routine

INFO = "[INFO] [1797800022.039634008] [mapper]: chi learned"


def test_routine_lines_are_info_logs_and_normal_starts_and_ends():
    assert routine(INFO)
    assert routine("[DEBUG] [1797800022.0] [x]: y")
    assert routine("started pid 12: /venv/bin/python -m cst_ros.nodes.mapper_node")
    assert routine("exited with code 0")
    for shown in (
        "[WARN] [1797800022.03] [mapper]: slow",
        "[ERROR] [1797800022.03] [mapper]: failed",
        "exited with code 1",
        "exited with code -9",
        "Traceback (most recent call last):",
        "bag_recorder: error: writing x failed: [Errno 28] No space left on device",
    ):
        assert not routine(shown), shown


def test_every_line_goes_to_its_process_log_and_launch_log(tmp_path):
    console = io.StringIO()
    log = RunLog(str(tmp_path / "logs"), console=console)
    log.write(f"[mapper] {INFO}\n")
    log.write("[mapper] [ERROR] [1797800022.03] [mapper]: failed\n")
    log.write("[transfer] exited with code 1\n")
    log.say("chi (Algorithm 2) learned: matched fraction 0.79")
    log.close()
    shown = console.getvalue().splitlines()
    assert shown == [
        "[mapper] [ERROR] [1797800022.03] [mapper]: failed",
        "[transfer] exited with code 1",
        "chi (Algorithm 2) learned: matched fraction 0.79",
    ]
    assert (tmp_path / "logs" / "mapper.log").read_text().splitlines() == [
        f"[mapper] {INFO}",
        "[mapper] [ERROR] [1797800022.03] [mapper]: failed",
    ]
    assert len((tmp_path / "logs" / "launch.log").read_text().splitlines()) == 4


def test_verbose_shows_every_line(tmp_path):
    console = io.StringIO()
    log = RunLog(str(tmp_path / "logs"), verbose=True, console=console)
    log.write(f"[mapper] {INFO}\n[mapper] started pid 3: x\n")
    assert console.getvalue().splitlines() == [f"[mapper] {INFO}", "[mapper] started pid 3: x"]


def test_logs_that_cannot_be_written_are_said_once_and_then_shown(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")  # a file where the log directory should be
    console = io.StringIO()
    log = RunLog(str(blocker / "logs"), console=console)
    log.write(f"[mapper] {INFO}\n")
    log.write(f"[mapper] {INFO}\n")
    shown = console.getvalue().splitlines()
    assert len(shown) == 3 and "the nodes' logs cannot be written" in shown[0], shown
    assert shown[1:] == [f"[mapper] {INFO}"] * 2
