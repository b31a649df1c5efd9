"""`cst-ros speedup` end to end on a tiny run: lines, JSON schema, plot, bad arguments."""

import json
import subprocess
import sys

import common_helpers
import pytest

from cst_ros import speedup


@pytest.fixture()
def tiny_config(tmp_path):
    return common_helpers.tiny_config(tmp_path, monitor_starts=30, max_outer=4)


def test_speedup_prints_and_writes_json_and_png(tiny_config, tmp_path, capsys):
    out_json, out_png = tmp_path / "s.json", tmp_path / "s.png"
    assert (
        speedup.main(
            [
                "--experiment",
                tiny_config,
                "--seeds",
                "3",
                "--points",
                "300",
                "--workers",
                "1",
                "--json",
                str(out_json),
                "--plot",
                str(out_png),
                "--quiet",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "speed-up to a near-optimal policy at 300 initial points" in text
    doc = json.loads(out_json.read_text())
    assert doc["command"] == "speedup" and doc["points"] == 300
    assert len(doc["rows"]) == 3 * 4  # seeds x arms (transfer, no_transfer, uniform, guarded)
    for r in doc["rows"]:
        # the curve on the seconds axis counts what the arm's total seconds count: chi and
        # pi_tr for transfer and guarded, and the guard's roll-outs for guarded
        extra = {"transfer": r["pi_tr_seconds"], "guarded": r["pi_tr_seconds"]}.get(r["arm"], 0)
        if r["arm"] == "guarded":
            assert r["guard_seconds"] > 0 and r["guard_chose"] in ("transfer", "no_transfer")
            extra += r["guard_seconds"]
        assert r["alg4_total_seconds"] == pytest.approx(r["alg4_seconds"] + extra)
        t = speedup._curve(r)[0]
        assert t[-1] == pytest.approx(r["alg4_round_seconds"][-1] + extra)
    assert {(s["baseline"], s["metric"]) for s in doc["speedup"]} == {
        (b, m) for b in ("no_transfer", "uniform") for m in ("rounds", "seconds")
    }
    for s in doc["speedup"]:
        assert set(s) >= {
            "experiment",
            "baseline",
            "metric",
            "geomean",
            "ci95_low",
            "ci95_high",
            "reached_tl",
            "reached_baseline",
        }
        assert 0 <= s["both_reached"] <= min(s["reached_tl"], s["reached_baseline"]) <= 3
        if s["geomean"] is not None and s["ci95_low"] is not None:
            assert s["ci95_low"] <= s["geomean"] <= s["ci95_high"]
    assert out_png.stat().st_size > 1000


@pytest.mark.parametrize(
    "args, message",
    [
        (["--seeds", "0"], "--seeds"),
        (["--points", "0"], "--points"),
        (["--experiment", "triple_mass"], "triple_mass"),
    ],
)
def test_speedup_rejects_bad_arguments(args, message):
    proc = subprocess.run(
        [sys.executable, "-m", "cst_ros.cli", "speedup", *args], capture_output=True, text=True
    )
    assert proc.returncode != 0 and message in proc.stderr
    assert "Traceback" not in proc.stderr
