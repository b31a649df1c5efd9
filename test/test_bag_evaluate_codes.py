"""Exit codes of `cst-ros bag evaluate`: 0 match; 1 a mismatch or a recorded output missing
(docs/cli.md: a wrong command line alone is 2)."""

import argparse

import pytest

from cst_ros import bag_evaluate


def _run(monkeypatch, checks, mismatches):
    report = {
        "bag": "x.mcap",
        "experiment": "e",
        "seed": 0,
        "samples": 1,
        "chi_matched_fraction": 1.0,
        "pi_tr_accepted_fraction": 1.0,
        "source_score": 1.0,
        "source_score_metric": "final_reward",
        "score_metric": "final_reward",
        "checks": checks,
        "fresh_evaluation": {},
        "fresh_starts": 1,
        "seconds": 0.0,
    }
    monkeypatch.setattr(bag_evaluate, "evaluate", lambda *a, **k: (report, mismatches))
    # a complete recording: these cases are about the checks (test_bag_pipeline covers loss)
    from cst_ros.bag import counts

    monkeypatch.setattr(counts, "check", lambda path: {"problems": [], "lost": 0})
    monkeypatch.setattr(counts, "summary_line", lambda result: "complete")
    args = argparse.Namespace(
        bag="x.mcap",
        params=None,
        tolerance=1e-9,
        fresh_starts=1,
        json=None,
        plot=None,
        allow_loss=False,
        model="recorded",
    )
    return bag_evaluate.run(args)


@pytest.mark.parametrize(
    "checks, mismatches, code",
    [
        ({"chi training set": 0.0}, [], 0),
        ({"chi training set": 1.0}, ["chi training set: differ"], 1),
        (
            {"chi training set": None, "pi1* Psi": 0.0},
            ["chi training set: /chi not in the bag"],
            1,
        ),
        ({"chi training set": None, "pi1* Psi": 1.0}, ["missing", "differ"], 1),
        ({"chi training set": None, "pi1* Psi": 0.0}, [], 1),  # missing, listed or not
    ],
)
def test_exit_codes(monkeypatch, capsys, checks, mismatches, code):
    assert _run(monkeypatch, checks, mismatches) == code
    out = capsys.readouterr().out
    assert ("missing" in out) == (None in checks.values())
