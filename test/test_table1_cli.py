"""`cst-ros table1` end to end on a tiny grid: table, JSON schema, plot, bad arguments."""

import json
import subprocess
import sys

import common_helpers
import pytest

from cst_ros import speedup, table1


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


def _closest_successor_distances(config, seeds, n):
    """Per seed: how close Algorithm 3 comes to the source policy's successor (the least
    distance over its target states), as pi_tr is built in the grid."""
    from cst_ros.core import experiment as ex

    setup = ex.Setup.load(config)
    out = {}
    for seed in seeds:
        pi1 = ex.learn_source_policy(setup, seed).policy_
        chi = ex.learn_chi(setup, n, seed)
        out[seed] = float(ex.learn_pi_tr(setup, chi, pi1, n, seed).distances_.min())
    return out


def test_a_seed_that_fails_is_one_line_and_the_others_go_on(tiny_config, tmp_path, capsys):
    # a beta2 between the two largest closest distances: that seed's pi_tr has no pair
    closest = _closest_successor_distances(tiny_config, range(3), 200)
    low, high = sorted(closest.values())[-2:]
    assert low < high, closest
    beta2, bad = (low + high) / 2, max(closest, key=closest.get)
    out = tmp_path / "t.json"
    argv = ["--experiment", tiny_config, "--seeds", "3", "--samples", "200", "--workers", "2"]
    argv += ["--set", f"transfer.beta2={beta2!r}", "--json", str(out), "--quiet"]
    assert table1.main(argv) == 1
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert (
        f"cst-ros table1: mass_spring seed {bad} failed: n=200, pi_tr (Algorithm 3): "
        f"ValueError: beta2: no target state has a successor within beta2=" in err[0]
    )
    assert err[-1].startswith(
        f"cst-ros table1: error: 1 of 3 seed runs failed: mass_spring seed {bad} "
    )
    assert len(err) == 2 and "Traceback" not in captured.err
    assert "mass_spring  (2 seeds" in captured.out  # the table of the others
    doc = json.loads(out.read_text())
    assert doc["partial"] is True and not doc["interrupted"]
    assert [(f["experiment"], f["seed"]) for f in doc["failed"]] == [("mass_spring", bad)]
    assert doc["failed"][0]["error"].startswith("n=200, pi_tr (Algorithm 3): ValueError: beta2")
    assert sorted({r["seed"] for r in doc["rows"]}) == sorted(set(range(3)) - {bad})
    assert len(doc["rows"]) == 2 * 4


def test_speedup_says_when_every_seed_failed(tiny_config, tmp_path, capsys):
    argv = ["--experiment", tiny_config, "--seeds", "2", "--points", "200", "--workers", "1"]
    assert speedup.main([*argv, "--set", "transfer.beta2=1e-9", "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert [ln.split(" failed: ")[0] for ln in err[:2]] == [
        f"cst-ros speedup: mass_spring seed {s}" for s in (0, 1)
    ]
    assert err[-1] == "cst-ros speedup: error: every seed run failed (each reason above)"


def _group(pgid):
    """The processes of process group ``pgid``."""
    import os

    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if os.getpgid(int(entry)) == pgid:
                    out.append(int(entry))
            except ProcessLookupError:
                pass
    return out


def test_ctrl_c_keeps_the_finished_seeds_and_resume_gives_the_full_run(tiny_config, tmp_path):
    import hashlib
    import os
    import signal
    import time
    from pathlib import Path

    part, resumed, full = (tmp_path / f"{n}.json" for n in ("part", "resumed", "full"))
    grid = ["table1", "--experiment", tiny_config, "--seeds", "4", "--samples", "1000"]
    # the coarse reference controllers of the tiny_config fixture, in the child too
    script = (
        "import pathlib, sys, pytest\nsys.path.insert(0, sys.argv[1])\nimport common_helpers\n"
        "from cst_ros import cli\nwith pytest.MonkeyPatch.context() as mp:\n"
        "    common_helpers.small_reference(mp, pathlib.Path(sys.argv[2]))\n"
        "    code = cli.main(sys.argv[3:])\nsys.exit(code)\n"
    )
    here = str(Path(__file__).parent)
    argv = [sys.executable, "-c", script, here, str(tmp_path), *grid]
    proc = subprocess.Popen(
        [*argv, "--workers", "2", "--json", str(part)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a terminal's job
    )
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if line.startswith("[1/4] "):  # one seed finished, the others running or waiting
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: the whole group
            break
    _, rest = proc.communicate(timeout=60)
    err = "".join(seen) + rest
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("cst-ros table1: interrupted: ") and f"--resume {part}" in last
    deadline = time.monotonic() + 10
    while _group(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _group(proc.pid) == []  # no worker left
    doc = json.loads(part.read_text())
    done = {r["seed"] for r in doc["rows"]}
    assert doc["partial"] and doc["interrupted"] and doc["references"] is None
    assert 1 <= len(done) < 4 and len(doc["rows"]) == 4 * len(done)
    assert {m["seed"] for m in doc["missing"]} == set(range(4)) - done

    quiet = [*grid[1:], "--workers", "1", "--quiet"]
    assert table1.main([*quiet, "--resume", str(part), "--json", str(resumed)]) == 0
    assert table1.main([*quiet, "--json", str(full)]) == 0
    a, b = json.loads(resumed.read_text()), json.loads(full.read_text())
    assert not a["partial"] and a["missing"] == [] and a["seeds"] == b["seeds"]

    def digest(row):
        kept = {k: v for k, v in row.items() if "seconds" not in k}
        return hashlib.sha256(json.dumps(kept, sort_keys=True).encode()).hexdigest()

    assert [digest(r) for r in a["rows"]] == [digest(r) for r in b["rows"]]
    # the finished seeds were taken as they were, timings included: not run again
    taken = [r for r in a["rows"] if r["seed"] in done]
    assert [r["alg4_seconds"] for r in taken] == [r["alg4_seconds"] for r in doc["rows"]]

    # a partial file of other parameters is refused, before any work
    other = [*quiet, "--set", "fvi.max_outer=4", "--resume", str(part)]
    proc = subprocess.run(
        [*argv[:5], "table1", *other], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 1
    assert proc.stderr.strip() == (
        f"cst-ros table1: error: --resume {part}: its mass_spring has other parameters "
        "(fvi.max_outer: 3 there, 4 here); resume with the same ones"
    )
