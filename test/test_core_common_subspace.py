"""Automatic common subspace: the paper's S_c on both experiments, a synthetic pair with a
known correspondence, a control that fails on wrong dynamics, determinism, bad input."""

import json

import numpy as np
import pytest
from scipy.linalg import expm

from cst_ros.core.common_subspace import SubspaceSearch, TaskVariables, candidate_pairings
from cst_ros.core.experiment import Setup, chi_stream

N = 1000


def transitions(setup, seed, n=N):
    S1, _, S1n = setup.source.sample_transitions(chi_stream(seed, n, "source"), n)
    S2, _, S2n = setup.target.sample_transitions(chi_stream(seed, n, "target"), n)
    return S1, S1n, S2, S2n


def permuted(desc, S, Sn, perm):
    """The same task with its state variables listed in the order ``perm``."""
    d = {
        "state_names": [desc["state_names"][i] for i in perm],
        "state_units": [desc["state_units"][i] for i in perm],
        "angle_names": list(reversed(desc["angle_names"])),
    }
    return d, S[:, perm], Sn[:, perm]


@pytest.fixture(scope="module", params=["mass_spring", "pendulum_cartpole"])
def setup(request):
    return Setup.load(request.param)


@pytest.mark.parametrize("permute", [False, True], ids=["given_order", "permuted"])
def test_picks_the_papers_subspace(setup, permute):
    truth = set(zip(setup.config.source.subspace, setup.config.target.subspace))
    hits = 0
    for seed in range(10):
        S1, S1n, S2, S2n = transitions(setup, seed)
        src, tgt = setup.source.describe(), setup.target.describe()
        if permute:
            src, S1, S1n = permuted(src, S1, S1n, np.arange(S1.shape[1])[::-1])
            tgt, S2, S2n = permuted(tgt, S2, S2n, [2, 0, 3, 1])
        search = SubspaceSearch(seed=seed).fit(src, tgt, S1, S1n, S2, S2n)
        got = set(zip(*search.subspace_))
        hits += got == truth
        best_k1 = max(r["score"] for r in search.ranking_ if r["k"] == 1)
        assert search.ranking_[0]["k"] == 2 and search.ranking_[0]["score"] > best_k1
    assert hits >= 9


def test_ranking_is_invariant_to_the_order_of_variables(setup):
    S1, S1n, S2, S2n = transitions(setup, 3)
    src, tgt = setup.source.describe(), setup.target.describe()
    a = SubspaceSearch(seed=1).fit(src, tgt, S1, S1n, S2, S2n)
    src_p, S1p, S1np = permuted(src, S1, S1n, [1, 0])
    tgt_p, S2p, S2np = permuted(tgt, S2, S2n, [3, 1, 0, 2])
    b = SubspaceSearch(seed=1).fit(src_p, tgt_p, S1p, S1np, S2p, S2np)

    def scores(s):
        return {frozenset(zip(r["source"], r["target"])): r["score"] for r in s.ranking_}

    sa, sb = scores(a), scores(b)
    assert sa.keys() == sb.keys()
    assert all(abs(sa[c] - sb[c]) < 1e-9 for c in sa)


def test_candidates_are_pruned_and_canonical(setup):
    src, tgt = TaskVariables("source", setup.source), TaskVariables("target", setup.target)
    cands = candidate_pairings(src, tgt)
    sets = {frozenset(zip(A, B)) for A, B in cands}
    assert len(sets) == len(cands)  # one candidate per set of pairs
    expected = 8 if setup.name == "mass_spring" else 3
    assert len(cands) == expected
    for A, B in cands:
        for i, j in zip(A, B):
            assert src.units[i] == tgt.units[j]
            assert src.is_angle(i) == tgt.is_angle(j)


def _oscillator(w, c, dt=0.2):
    return expm(np.array([[0.0, 1.0], [-w * w, -c]]) * dt)


def synthetic(seed, distractor, n=N):
    """Source (x, v): a damped, forced oscillator.  Target (w, b, z, d): b, d follow the
    source's dynamics exactly; (z, w) is a distractor with the same units and ranges."""
    rng = np.random.default_rng(seed)
    M = _oscillator(3.9, 1.0)
    lo, hi = np.array([-1.0, -3.0]), np.array([3.0, 3.0])
    S1 = rng.uniform(lo, hi, (n, 2))
    S1n = S1 @ M.T + np.outer(rng.choice([-0.6, 0.0, 0.6], n), [0.0, 1.0])
    S2 = rng.uniform(np.tile(lo, 2), np.tile(hi, 2), (n, 4))
    S2n = np.empty_like(S2)
    S2n[:, :2] = S2[:, :2] @ M.T + np.outer(rng.choice([-0.6, 0.0, 0.6], n), [0.0, 1.0])
    if distractor == "noise":  # no dynamics at all
        S2n[:, 2:] = rng.uniform(lo, hi, (n, 2))
    else:  # another oscillator ("slow") or the source's dynamics run backwards ("reversed")
        D = _oscillator(2.0, 0.5) if distractor == "slow" else np.linalg.inv(M)
        S2n[:, 2:] = S2[:, 2:] @ D.T
    order = [3, 0, 2, 1]  # w, b, z, d
    src = {"state_names": ["x", "v"], "state_units": ["m", "m/s"], "angle_names": []}
    tgt = {"state_names": ["w", "b", "z", "d"], "state_units": ["m/s", "m", "m", "m/s"]}
    return src, tgt, S1, S1n, S2[:, order], S2n[:, order]


@pytest.mark.parametrize("distractor", ["slow", "reversed", "noise"])
def test_recovers_a_known_correspondence(distractor):
    for seed in range(3):
        s = SubspaceSearch(seed=seed).fit(*synthetic(seed, distractor))
        assert set(zip(*s.subspace_)) == {("x", "b"), ("v", "d")}
        wrong = [r for r in s.ranking_ if set(r["target"]) == {"z", "w"}]
        assert len(wrong) == 1
        if distractor != "slow":  # the control fails: no or opposite dynamics score <= 0
            assert wrong[0]["score"] < 0.2
        assert s.ranking_[0]["score"] > wrong[0]["score"] + 1.0


def test_system_and_description_agree_and_diagnostics_are_json():
    setup = Setup.load("pendulum_cartpole")
    S1, S1n, S2, S2n = transitions(setup, 0, 400)
    a = SubspaceSearch(seed=2).fit(setup.source, setup.target, S1, S1n, S2, S2n)
    b = SubspaceSearch(seed=2).fit(
        setup.source.describe(), setup.target.describe(), S1, S1n, S2, S2n
    )
    assert a.ranking_ == b.ranking_  # deterministic given the seed
    assert a.subspace_ == (("theta", "omega"), ("theta", "omega"))
    d = json.loads(json.dumps(a.diagnostics()))
    assert d["subspace"] == {"source": ["theta", "omega"], "target": ["theta", "omega"]}
    assert d["n_candidates"] == 3 and len(d["ranking"]) == 3 and d["seconds"] >= 0
    assert [r["score"] for r in d["ranking"]] == sorted(
        (r["score"] for r in d["ranking"]), reverse=True
    )


def test_units_are_optional_and_angles_still_prune():
    src, tgt, S1, S1n, S2, S2n = synthetic(0, "slow")
    del tgt["state_units"]
    s = SubspaceSearch(max_dim=1).fit(src, tgt, S1, S1n, S2, S2n)
    assert s.n_candidates_ == 8  # 2 source x 4 target variables, all k = 1
    tgt["angle_names"] = ["w"]
    assert SubspaceSearch(max_dim=1).fit(src, tgt, S1, S1n, S2, S2n).n_candidates_ == 6


def test_rejects_bad_input():
    src, tgt, S1, S1n, S2, S2n = synthetic(0, "slow", n=50)
    s = SubspaceSearch()
    with pytest.raises(ValueError, match="S1:"):
        bad = S1.copy()
        bad[3, 1] = np.nan
        s.fit(src, tgt, bad, S1n, S2, S2n)
    with pytest.raises(ValueError, match="S2_next:"):
        s.fit(src, tgt, S1, S1n, S2, S2n[:-1])
    with pytest.raises(ValueError, match="S2:"):
        s.fit(src, tgt, S1, S1n, S2[:, :3], S2n)
    with pytest.raises(ValueError, match="S1:"):
        s.fit(src, tgt, S1[:0], S1n[:0], S2, S2n)
    with pytest.raises(ValueError, match="S1:"):
        s.fit(src, tgt, S1[:3], S1n[:3], S2, S2n)  # fewer than n_neighbors + 1
    with pytest.raises(ValueError, match="source:"):
        s.fit({"names": ["x"]}, tgt, S1, S1n, S2, S2n)
    with pytest.raises(ValueError, match="target:"):
        s.fit(src, 42, S1, S1n, S2, S2n)
    with pytest.raises(ValueError, match="state_units"):
        s.fit(src, {**tgt, "state_units": ["m"]}, S1, S1n, S2, S2n)
    with pytest.raises(ValueError, match="angle_names"):
        s.fit(src, {**tgt, "angle_names": ["q"]}, S1, S1n, S2, S2n)
    with pytest.raises(ValueError, match="no source/target variable pair"):
        s.fit(src, {**tgt, "state_units": ["s"] * 4}, S1, S1n, S2, S2n)
    for kw in ({"n_neighbors": 0}, {"n_shuffles": 1.5}, {"max_dim": 0}, {"seed": -1}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            SubspaceSearch(**kw)
    with pytest.raises(ValueError, match="not fitted"):
        SubspaceSearch().diagnostics()
