"""`cst-ros table1` end to end on a tiny grid: table, JSON schema, plot, bad arguments."""

import json
import subprocess
import sys

import common_helpers
import pytest

from cst_ros import table1


@pytest.fixture()
def tiny_config(tmp_path, monkeypatch):
    common_helpers.small_reference(monkeypatch, tmp_path)
    return common_helpers.tiny_config(tmp_path, max_outer=3)


def test_table1_prints_the_table_and_writes_json_and_png(tiny_config, tmp_path, capsys):
    out_json, out_png = tmp_path / "t.json", tmp_path / "t.png"
    assert (
        table1.main(
            [
                "--experiment",
                tiny_config,
                "--seeds",
                "2",
                "--samples",
                "200,300",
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
    assert "no_transfer" in text and "uniform" in text and "paper" in text
    assert "paired differences" in text and "speed-up" in text
    doc = json.loads(out_json.read_text())
    assert doc["schema_version"] == table1.SCHEMA_VERSION
    assert doc["seeds"] == [0, 1] and doc["samples"] == [200, 300]
    assert len(doc["rows"]) == 2 * 2 * 4  # seeds x samples x arms
    assert {r["arm"] for r in doc["rows"]} == {"transfer", "no_transfer", "uniform", "guarded"}
    assert "guarded" in text and "TL " in text  # the guard's acceptance count
    for r in doc["rows"]:
        if r["arm"] == "guarded":
            assert r["guard_chose"] in ("transfer", "no_transfer") and "guard_score" in r
    for r in doc["rows"]:
        assert {
            "alg4_rounds_to_near_optimal",
            "alg4_seconds_to_near_optimal",
            "alg4_stop_reason",
            "pi_tr_seconds",
        } <= set(r)
    assert {(d["arm"], d["baseline"]) for d in doc["paired"]} == {
        ("transfer", "no_transfer"),
        ("transfer", "uniform"),
        ("guarded", "no_transfer"),
        ("guarded", "transfer"),
    }
    assert {s["metric"] for s in doc["speedup"]} == {
        "rounds",
        "seconds",
        "rmst_rounds",
        "rmst_seconds",
    }
    assert {s["near_optimal"] for s in doc["speedup"]} == {"best_arm", "reference"}
    assert {
        (s["samples"], s["budget"]) for s in doc["speedup"] if s["metric"] == "rmst_rounds"
    } == {
        (200, 3),
        (300, 3),
    }
    assert set(doc["references"]) == {"mass_spring"}
    assert "near-ref" in text and "RMST rds" in text and "R_ref" in text
    entry = doc["summary"][0]
    assert set(entry) >= {
        "experiment",
        "samples",
        "arm",
        "seeds",
        "fixed_final_reward",
        "alg4_iterations",
        "alg4_seconds",
    }
    assert set(entry["fixed_final_reward"]) == {"mean", "ci95"}
    for e in doc["summary"]:  # the A4 part's time to 0.95 x R_ref
        mine = [r for r in doc["rows"] if (r["samples"], r["arm"]) == (e["samples"], e["arm"])]
        assert e["reached_reference"] == sum(
            r["alg4_rounds_to_reference"] is not None for r in mine
        )
        assert e["budget_rounds"] == 3 and 1 <= e["rmst_rounds"] <= 3
        assert e["reference_kind"] == "grid_vi"
    assert out_png.stat().st_size > 1000


def test_table1_is_deterministic_across_worker_counts(tiny_config, tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    for workers, path in ((1, a), (2, b)):
        table1.main(
            [
                "--experiment",
                tiny_config,
                "--seeds",
                "2",
                "--samples",
                "200",
                "--workers",
                str(workers),
                "--json",
                str(path),
                "--quiet",
            ]
        )
    ra, rb = (json.loads(p.read_text())["rows"] for p in (a, b))
    strip = lambda rows: [{k: v for k, v in r.items() if "seconds" not in k} for r in rows]  # noqa: E731
    assert strip(ra) == strip(rb)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--seeds", "0"], "--seeds"),
        (["--samples", "ten"], "--samples"),
        (["--samples", "0"], "--samples"),
        (["--experiment", "triple_mass"], "triple_mass"),
        (["--set", "fvi.nope=1"], "fvi.nope"),
        (["--set", "fvi.sample_handling"], "KEY=VALUE"),
        # issue 28, F4: 9.5 GB in 18 s and nothing printed; the one sample limit instead
        (["--samples", "100000000"], "--samples 100000000: out of range [1, 500000]"),
        (
            ["--experiment", "mass_spring", "--seeds", "1", "--samples", "300000"],
            "samples=300000: at most 200000 for this target task",
        ),
        # issue 28, F10: a cKDTree traceback inside Algorithm 2
        (
            ["--experiment", "pendulum_cartpole", "--seeds", "1", "--samples", "200"]
            + ["--set", "target.subspace=[x, xdot]"],
            "cannot pair the source's 'theta' (an angle, rad) with the target's 'x'",
        ),
    ],
)
def test_table1_rejects_bad_arguments(args, message):
    proc = subprocess.run(
        [sys.executable, "-m", "cst_ros.cli", "table1", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_set_overrides_a_parameter_of_every_experiment(tiny_config, tmp_path):
    out = tmp_path / "o.json"
    assert (
        table1.main(
            [
                "--experiment",
                tiny_config,
                "--seeds",
                "1",
                "--samples",
                "200",
                "--workers",
                "1",
                "--json",
                str(out),
                "--quiet",
                "--set",
                "fvi.sample_handling=replace",
                "--set",
                "fvi.max_outer=2",
            ]
        )
        == 0
    )
    doc = json.loads(out.read_text())
    (params,) = doc["experiments"].values()
    assert params["fvi"]["sample_handling"] == "replace" and params["fvi"]["max_outer"] == 2
    assert all(r["alg4_iterations"] <= 2 for r in doc["rows"])
