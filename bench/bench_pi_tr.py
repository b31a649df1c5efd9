"""Where the seconds of building chi and pi_tr (Algorithms 2 and 3) go.

    python bench/bench_pi_tr.py [--points 7000] [--repeats 5]

For each paper experiment this builds chi and pi_tr as `cst-ros table1` does (seed 0,
``--points`` transitions and states) and prints the best-of-``repeats`` wall seconds,
the part of it spent in the KD-tree's k-nearest-neighbour queries of the LWRs (timed
inside the same builds), and the same queries again with the tree's ``workers=2``.  The
queries are exact (k = 16 in the standardised, angle-embedded states) and their count is
fixed by Algorithm 3: chi at the m states and at their successors under every target
action.  Their seconds are therefore a floor of the build under scipy's cKDTree, which the
ratio column compares against the build.  "no LWR arithmetic" is the build with the LWR's
arithmetic removed (the queries kept, the nearest neighbour's output as the prediction)
and Algorithm 3's dynamics, chi's fit and pi_tr's tree as they are: what the build cannot
lose without fewer or cheaper queries.  "+ gather, Gram" adds back the least numpy work
any local linear fit of the k neighbours needs, short of its solve: their weights, one
gather of their inputs and outputs, weighted and reduced over k by one batched product
(the LWR does that, plus centring and a vectorised Cholesky solve).  It is a floor of
the build in numpy (docs/results.md weighs both against C2 in seconds).  The
builds alternate within each repeat, so that the VM's changing speed hits all alike.
"""

import argparse
import os
import sys
import time

import numpy as np
import scipy.spatial
from scipy.spatial import cKDTree

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from cst_ros.core import experiment, lwr  # noqa: E402


class _TimedTree:
    """A cKDTree whose ``query`` calls are timed and remembered (for a re-run)."""

    log: list = []

    def __init__(self, data):
        self._tree = cKDTree(data)
        self.data = self._tree.data

    def query(self, x, k=1, **kw):
        t = time.perf_counter()
        out = self._tree.query(x, k=k, **kw)
        _TimedTree.log.append((self._tree, x, k, time.perf_counter() - t))
        return out


def _queries_only(self, Q):
    """LocallyWeightedRegression._predict_chunk without its arithmetic: the same queries."""
    _, idx = self.tree_.query(Q / self.scale_, k=min(self.n_neighbors, self.X_.shape[0]))
    return self.Y_[idx[:, 0]]


def _gram_only(self, Q):
    """The same queries plus the least numpy work of any local linear fit of the k
    neighbours, short of its solve: their weights, one gather of their inputs and
    outputs, weighted, reduced over k by one batched product (the moments, unsolved)."""
    Qs = Q / self.scale_
    dist, idx = self.tree_.query(Qs, k=min(self.n_neighbors, self.X_.shape[0]))
    w = np.exp(-0.5 * (dist / np.maximum(dist[:, -1:], 1e-12)) ** 2)
    G = self.XY_[idx]  # (m, k, dx + dy)
    Gw = G * w[:, :, None]
    Gw[:, :, : Qs.shape[1]].transpose(0, 2, 1) @ G
    return self.Y_[idx[:, 0]]


def best_of(repeats, fn):
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def build(setup, src_policy, n):
    chi = experiment.learn_chi(setup, n, 0)
    experiment.learn_pi_tr(setup, chi, src_policy, n, 0)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=7000, help="n (default 7000)")
    parser.add_argument("--repeats", type=int, default=5, help="best of (default 5)")
    args = parser.parse_args(argv)
    print(f"chi + pi_tr at {args.points} points, best of {args.repeats}, seconds")
    print(
        f"{'experiment':<18} | {'build':>6} | {'kNN':>6} | {'share':>5} | {'kNN w2':>6} | "
        f"{'no LWR arithmetic':>17} | {'+ gather, Gram':>15} | queries"
    )
    for name in ("mass_spring", "pendulum_cartpole"):
        setup = experiment.Setup.load(name)
        src = experiment.learn_source_policy(setup, 0)
        build(setup, src.policy_, args.points)  # warm-up
        best, best_log, bare = np.inf, None, {}
        full = lwr.LocallyWeightedRegression._predict_chunk
        # the three builds alternate, so that a change of the VM's speed hits all alike
        for _ in range(args.repeats):
            _TimedTree.log = []
            # the LWR imports its tree class when it fits (lazily, for the nodes' start-up)
            scipy.spatial.cKDTree = _TimedTree
            try:
                t = time.perf_counter()
                build(setup, src.policy_, args.points)
                wall = time.perf_counter() - t
            finally:
                scipy.spatial.cKDTree = cKDTree
            if wall < best:
                # the LWRs' queries (k > 1), not Algorithm 2's nearest-pattern match
                best, best_log = wall, [e for e in _TimedTree.log if e[2] > 1]
            try:
                for key, chunk in (("queries", _queries_only), ("gram", _gram_only)):
                    lwr.LocallyWeightedRegression._predict_chunk = chunk
                    sec = best_of(1, lambda s=setup, p=src.policy_: build(s, p, args.points))
                    bare[key] = min(bare.get(key, np.inf), sec)
            finally:
                lwr.LocallyWeightedRegression._predict_chunk = full
        knn = sum(e[3] for e in best_log)
        t = time.perf_counter()
        for tree, x, k, _ in best_log:
            tree.query(x, k=k, workers=2)
        knn2 = time.perf_counter() - t
        count = sum(len(e[1]) for e in best_log)
        print(
            f"{name:<18} | {best:6.3f} | {knn:6.3f} | {knn / best:5.0%} | {knn2:6.3f} | "
            f"{bare['queries']:6.3f} s ({bare['queries'] / best:4.0%}) | "
            f"{bare['gram']:6.3f} s ({bare['gram'] / best:4.0%}) | {count} (k = {best_log[0][2]})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
