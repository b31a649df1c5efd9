"""gymnasium tasks: the cost of stepping an env one state at a time.

    python bench/bench_gym.py [--n 10000]

A gymnasium kind's ``dynamics`` sets ``env.unwrapped.state`` and calls the env's own
``step`` once per state (the one Python loop over samples the project allows; the env has
no batched form).  For each env of core/gym_tasks.ENVS this prints the seconds per 10^4
successors, against the vectorised built-in system of the same size measured in this run
(cart-pole for 4 state variables, the inverted pendulum for 2), and the ratio.
"""

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from cst_ros.core import gym_tasks  # noqa: E402
from cst_ros.core.tasks import make_system  # noqa: E402

BUILT_IN_OF_DIM = {2: "inverted_pendulum", 4: "cartpole"}


def per_10k(system, n, repeats=3):
    """Best-of-``repeats`` seconds for the successors of n states x every action, per 10^4."""
    rng = np.random.default_rng(0)
    states = system.sample_states(rng, n)
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        system.successors(states)
        best = min(best, time.perf_counter() - t)
    return best / (n * system.n_actions) * 1e4


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=10_000, help="states per env (default 10^4)")
    args = parser.parse_args(argv)
    baseline = {dim: per_10k(make_system(kind), args.n) for dim, kind in BUILT_IN_OF_DIM.items()}
    print(f"{'kind':34s} {'s / 10^4 successors':>20s} {'built-in':>10s} {'ratio':>8s}")
    for kind in gym_tasks.kinds():
        system = make_system(kind)
        cost = per_10k(system, args.n)
        dim = 4 if system.state_dim > 2 else 2
        base = baseline[dim]
        print(
            f"{kind:34s} {cost:20.4f} {base:10.5f} {cost / base:7.0f}x"
            f"   ({BUILT_IN_OF_DIM[dim]}, vectorised)"
        )


if __name__ == "__main__":
    main()
