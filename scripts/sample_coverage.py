#!/usr/bin/env python3
"""Why an arm's samples help Algorithm 1 or not: the samples each prior gives, measured.

For each seed, the three arms' kind of initial samples at n target samples: roll-outs of
``fvi.rollout_length`` steps of pi_tr (transfer) and of the random prior (no_transfer)
from box states, and states uniform in the box (uniform). The priors are the runs' own;
the roll-outs' start states are drawn here (not the runs' streams). Per arm it prints:

  m     the samples (a roll-out that reaches a terminal state ends early);
  term  the share of their successors (every action) that are terminal: what tells
        FVI where an episode ends;
  gap   the mean distance from 2000 random box states to the nearest sample, in units of
        the box (each variable scaled to [0, 1]): how well the samples cover the box.

  python scripts/sample_coverage.py config/pendulum_gym_cartpole.yaml --n 1000 --seeds 100-104
"""

import argparse

import numpy as np
from scipy.spatial import cKDTree

from cst_ros.core.experiment import (
    Setup,
    learn_chi,
    learn_pi_tr,
    learn_source_policy,
    random_prior,
    uniform_samples,
)
from cst_ros.core.policies import rollout


def arm_samples(setup: Setup, n: int, seed: int) -> dict[str, np.ndarray]:
    """The three arms' initial sample states (m, d) at n target samples."""
    T, length = setup.target, setup.config.fvi.rollout_length
    pi1 = learn_source_policy(setup, seed).policy_
    pi_tr = learn_pi_tr(setup, learn_chi(setup, n, seed), pi1, n, seed)
    rng = np.random.default_rng(seed)
    out = {}
    for name, policy in (("transfer", pi_tr), ("no_transfer", random_prior(setup, n, seed))):
        states, actions = rollout(T, policy, T.sample_states(rng, n // length), length)
        out[name] = states[:-1][~np.isnan(actions)]  # the states an action was taken in
    out["uniform"] = uniform_samples(setup, n, seed)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("experiment", help="an experiment under config/ or an experiment file")
    p.add_argument("--n", type=int, default=1000, help="target samples (default 1000)")
    p.add_argument("--seeds", default="100-104", help="first-last (default 100-104)")
    args = p.parse_args()
    first, last = (int(v) for v in args.seeds.split("-"))
    setup = Setup.load(args.experiment)
    T = setup.target
    lo, hi = T.state_low, T.state_high
    probe = (T.sample_states(np.random.default_rng(7), 2000) - lo) / (hi - lo)
    for seed in range(first, last + 1):
        cells = []
        for name, S in arm_samples(setup, args.n, seed).items():
            term = T.terminal(T.successors(S).reshape(-1, T.state_dim)).mean()
            gap = cKDTree((S - lo) / (hi - lo)).query(probe)[0].mean()
            cells.append(f"{name}: m={len(S)} term {term:.3f} gap {gap:.3f}")
        print(seed, " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
