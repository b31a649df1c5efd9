"""Automatic common subspace: search time at n = 1000 against one Algorithm 2 fit.

    python bench/bench_common_subspace.py [--n 1000] [--repeat 3]

For both experiments: ``SubspaceSearch.fit`` on n source and n target transitions (the
ones Algorithm 2 learns chi from), and as the baseline of the same process one
``InterStateMapping`` fit on the paper's subspace with the same data
(``Setup.mapping().fit``).  Target: the search <= 5 s at n = 1000 on 2 cores.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from cst_ros.core.common_subspace import SubspaceSearch  # noqa: E402
from cst_ros.core.experiment import Setup, chi_stream  # noqa: E402


def best_of(repeat, fn, *a):
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn(*a)
        best = min(best, time.perf_counter() - t)
    return out, best


def bench(name, n, repeat, seed=0):
    setup = Setup.load(name)
    S1, _, S1n = setup.source.sample_transitions(chi_stream(seed, n, "source"), n)
    S2, _, S2n = setup.target.sample_transitions(chi_stream(seed, n, "target"), n)
    search, t_search = best_of(
        repeat,
        lambda: SubspaceSearch(seed=seed).fit(setup.source, setup.target, S1, S1n, S2, S2n),
    )
    _, t_base = best_of(repeat, lambda: setup.mapping().fit(S1, S1n, S2, S2n))
    src, tgt = search.subspace_
    ok = t_search <= 5.0
    print(
        f"[{name} n={n}] search {t_search:.3f} s over {search.n_candidates_} candidates "
        f"(target <= 5 s: {'ok' if ok else 'MISSED'}), baseline chi fit {t_base:.3f} s, "
        f"ratio search/baseline = {t_search / t_base:.1f}x; picked "
        f"({', '.join(src)}) <-> ({', '.join(tgt)}), margin "
        f"{search.ranking_[0]['score'] - search.ranking_[1]['score']:.3f} nats"
    )
    return ok


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    ok = [bench(name, args.n, args.repeat) for name in ("mass_spring", "pendulum_cartpole")]
    sys.exit(0 if all(ok) else 1)


if __name__ == "__main__":
    main()
