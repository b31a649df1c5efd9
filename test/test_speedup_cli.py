"""`cst-ros speedup` end to end on a tiny run: lines, JSON schema, plot, bad arguments."""

import json
import subprocess
import sys

import common_helpers
import pytest

from cst_ros import speedup


@pytest.fixture()
def tiny_config(tmp_path, monkeypatch):
    common_helpers.small_reference(monkeypatch, tmp_path)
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
    assert doc["schema_version"] == speedup.SCHEMA_VERSION == 2
    kinds = {"rounds", "seconds"}
    assert {(s["baseline"], s["metric"], s["near_optimal"]) for s in doc["speedup"]} == {
        (b, m, near)
        for b in ("no_transfer", "uniform")
        for m, near in [(m, n) for m in kinds for n in ("best_arm", "reference")]
        + [("rmst_rounds", "reference"), ("rmst_seconds", "reference")]
    }
    longest = max(r["alg4_total_seconds"] for r in doc["rows"])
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
        if s["metric"] in kinds:
            assert 0 <= s["both_reached"] <= min(s["reached_tl"], s["reached_baseline"]) <= 3
        else:  # restricted mean times: every seed counts, never reached = the budget
            assert {"budget", "p_value", "rmst_transfer", "rmst_baseline"} <= set(s)
            assert s["budget"] == (4 if s["metric"] == "rmst_rounds" else longest)
            assert s["geomean"] is not None and 0 < s["p_value"] <= 1
            assert s["seeds"] == 3 and s["reference_kind"] == "grid_vi"
        if s["geomean"] is not None and s["ci95_low"] is not None:
            assert s["ci95_low"] <= s["geomean"] <= s["ci95_high"]
    assert {s["budget_factor"] for s in doc["budget_sensitivity"]} == {0.5, 2.0}
    assert {s["budget"] for s in doc["budget_sensitivity"] if s["metric"] == "rmst_rounds"} == {
        2,
        8,
    }
    (ref,) = doc["references"].values()
    assert ref["reference_kind"] == "grid_vi" and set(ref["per_seed"]) == {"0", "1", "2"}
    for r in doc["rows"]:
        assert r["near_optimal_reference_kind"] == "best_arm"
        assert r["reference_kind"] == "grid_vi" and r["alg4_max_outer"] == 4
        assert r["reference_reward"] == ref["per_seed"][str(r["seed"])]["monitor"]
        k = r["alg4_rounds_to_reference"]
        if k is None:
            assert max(r["alg4_monitor_rewards"]) < 0.95 * r["reference_reward"]
        else:
            assert r["alg4_monitor_rewards"][k - 1] >= 0.95 * r["reference_reward"]
    for e in doc["time_to_event"]:
        runs = [r for r in doc["rows"] if r["arm"] == e["arm"]]
        assert e["reached"] == sum(r["alg4_rounds_to_reference"] is not None for r in runs)
        heights = [round(f * e["runs"], 9) for f in e["curve_rounds"]["fraction"]]
        assert all(h == int(h) for h in heights) and heights[-1] == e["reached"]
    assert "restricted mean time to near-optimal" in text and "budget sensitivity" in text
    assert out_png.stat().st_size > 1000


@pytest.mark.parametrize(
    "args, message",
    [
        (["--seeds", "0"], "--seeds"),
        (["--points", "0"], "--points"),
        (["--points", "600000"], "--points 600000: out of range [1, 500000]"),  # issue 28, F4
        (["--experiment", "triple_mass"], "triple_mass"),
    ],
)
def test_speedup_rejects_bad_arguments(args, message):
    proc = subprocess.run(
        [sys.executable, "-m", "cst_ros.cli", "speedup", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0 and message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_a_seeds_timed_stages_start_after_the_cores_lazy_imports():
    # a fresh interpreter, as a grid worker: the first chi + pi_tr build there used to
    # carry scipy.spatial's import (as long as the build), charged to one seed's transfer
    code = (
        "import sys\n"
        "from cst_ros.core import experiment\n"
        "def first_stage(setup, seed):\n"
        "    lazy = ('scipy.spatial', 'scipy.linalg', 'scipy.special')\n"
        "    print('imported before timing:', all(m in sys.modules for m in lazy))\n"
        "    raise SystemExit(0)\n"
        "experiment.learn_source_policy = first_stage\n"
        "experiment.run_seed(experiment._as_config('mass_spring'), 0, [100])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "imported before timing: True" in out.stdout
