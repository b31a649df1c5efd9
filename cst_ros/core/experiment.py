"""The paper's experiments end to end (Section 6, Table 1), on the core library only.

For one experiment, seed and target sample count n:

1. pi1*: Algorithm 4 with a random prior on the source task (paper, Section 6.1.2).
2. chi: Algorithm 2 on n1 = n2 = n random transitions of each task.
3. pi_tr: Algorithm 3 on n random target states.
4. Three arms from the same start states, each with f = n initial samples:
   ``transfer`` (pi_tr roll-outs), ``no_transfer`` (roll-outs of a uniformly random
   policy) and ``uniform`` (uniform states in the box, Algorithm 1 line 1 literally);
   and ``guarded``: the negative-transfer guard's verdict on pi_tr, then the transfer or
   the no-transfer arm (the same run, not run twice);
   - "fixed": Algorithm 1 on those samples (the paper's Figure 3/4 reward);
   - "alg4": Algorithm 4 from them, re-sampling greedily (the Table 1 time), its greedy
     policy watched after every round on a fixed monitor set of states.
5. Every greedy policy is evaluated from the same 1000 random start states; rounds and
   seconds to a near-optimal policy (``evaluation.time_to_near_optimal``) are measured
   against the best monitor reward any arm of the seed reaches.

Every random draw comes from ``numpy.random.SeedSequence([seed, n, stage])``, so a seed
gives the same numbers in any process and in any order of runs.
"""

import os
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._validation import positive_int
from .common_subspace import SubspaceSearch
from .config import ExperimentConfig
from .dynamics_model import LearnedDynamics, LearnedSystem
from .evaluation import (
    Monitor,
    confidence_interval,
    evaluate_policy,
    near_optimal_reference,
    time_to_near_optimal,
)
from .features import Features
from .fitted_value_iteration import FittedValueIteration, FittedValueIterationTransfer
from .inter_state_mapping import InterStateMapping
from .policies import Policy, RandomPolicy
from .state_space import StateSpace
from .systems import System
from .tasks import make_system
from .transfer_guard import NegativeTransferGuard
from .transferred_policy import TransferredPolicy

# Stage ids of the random streams (never reorder: results depend on them).
(
    _SOURCE,
    _CHI_SRC,
    _CHI_TGT,
    _PI_TR,
    _STARTS,
    _EVAL,
    _RANDOM_PRIOR,
    _SOURCE_PRIOR,
    _UNIFORM,
    _MONITOR,
    _SOURCE_NOISE,
    _ROLLOUT_NOISE,
    _EVAL_NOISE,
    _MONITOR_NOISE,
    _GUARD,
    _SUBSPACE,
) = range(16)
ARMS = ("transfer", "no_transfer", "uniform", "guarded")


def stream(seed: int, n: int, stage: int) -> np.random.Generator:
    """The Generator of one stage of one run."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(n), int(stage)]))


def evaluation_noise(seed: int, n: int) -> np.random.Generator:
    """A fresh Generator of the process noise of evaluation roll-outs at (seed, n); every
    policy of a run is evaluated on the same noise (paired).  n = 0 for the source task.
    Unused (nothing drawn) on a system without process noise."""
    return stream(seed, n, _EVAL_NOISE)


def chi_stream(seed: int, n: int, role: str) -> np.random.Generator:
    """The Generator of the transitions Algorithm 2 learns chi from, for ``role``
    ``"source"`` or ``"target"`` (the simulator nodes draw from the same one)."""
    if role not in ("source", "target"):
        raise ValueError(f"role: expected 'source' or 'target', got {role!r}")
    return stream(seed, n, _CHI_SRC if role == "source" else _CHI_TGT)


@dataclass
class Setup:
    """Everything an experiment needs: its ``ExperimentConfig`` and the two tasks.

    ``source`` / ``target`` are core ``System`` objects (or the nodes' ``RemoteSystem``);
    the spaces are their state spaces with the configured common subspace.
    """

    config: ExperimentConfig
    source: System
    target: System
    source_space: StateSpace
    target_space: StateSpace

    @property
    def name(self) -> str:
        """The experiment's name (a label)."""
        return self.config.experiment

    @classmethod
    def from_config(cls, config: ExperimentConfig) -> "Setup":
        """The setup of ``config`` with local systems."""
        if isinstance(config, dict):  # a nested parameter dict (a YAML file's view)
            config = ExperimentConfig.from_dict(config)
        if not isinstance(config, ExperimentConfig):
            raise ValueError(
                f"config: expected an ExperimentConfig or its nested dict, got "
                f"{type(config).__name__}"
            )
        source = make_system(**config.source.system)
        target = make_system(**config.target.system)
        return cls(
            config,
            source,
            target,
            source.space(config.source.subspace),
            target.space(config.target.subspace),
        )

    @classmethod
    def load(cls, name_or_path: str) -> "Setup":
        """The setup of ``config/<name>.yaml`` (or of a parameter file's path)."""
        return cls.from_config(ExperimentConfig.from_yaml(name_or_path))

    def gamma(self, task: str) -> float:
        """The discount of ``task``'s FVI: the experiment's, or ``source.gamma`` if set."""
        own = getattr(getattr(self.config, task), "gamma", 0.0)
        return own if own > 0 else self.config.gamma

    def fvi_kwargs(self, task: str) -> dict:
        """Algorithm 1's constructor arguments for ``task`` ('source' or 'target')."""
        c = self.config
        return dict(
            gamma=self.gamma(task),
            features=getattr(c, task).features,
            tol=c.fvi.tol,
            max_iter=c.fvi.max_iter,
        )

    def alg4(self, task: str) -> FittedValueIterationTransfer:
        """Algorithm 4 for ``task`` ('source' or 'target'): the ``fvi`` parameters, with
        the task's own ``sample_handling`` and ``stop`` where it has them (pi1* is
        learned with the protocol that solves the source task, see docs/protocol.md)."""
        f, own = self.config.fvi, getattr(self.config, task)
        sample_handling = getattr(own, "sample_handling", f.sample_handling)
        stop = getattr(own, "stop", f.stop)
        return FittedValueIterationTransfer(
            rollout_length=f.rollout_length,
            outer_tol=f.outer_tol,
            max_outer=f.max_outer,
            sample_handling=sample_handling,
            policy_tol=f.policy_tol if stop != "psi" else None,
            reward_tol=f.reward_tol if stop == "policy_or_reward" else None,
            patience=f.patience,
            **self.fvi_kwargs(task),
        )

    def horizon(self, system: System) -> int:
        """The evaluation (and monitor) horizon on ``system``: an episodic task's own
        ``max_episode_steps`` (gymnasium's convention), else ``evaluation.horizon``."""
        steps = getattr(system, "max_episode_steps", None)
        return self.config.evaluation.horizon if steps is None else int(steps)

    def monitor(self, system: System, seed: int) -> Monitor:
        """The fixed monitor states of a run (the same for every arm and round), drawn
        as evaluation start states are."""
        e = self.config.evaluation
        states = system.sample_start_states(stream(seed, 0, _MONITOR), e.monitor_starts)
        return Monitor(system, states, self.horizon(system), rng=stream(seed, 0, _MONITOR_NOISE))

    def mapping(self, subspace: tuple | None = None) -> InterStateMapping:
        """Algorithm 2's estimator with the ``mapping`` parameters; ``subspace`` =
        (source names, target names) replaces the configured common subspace."""
        m = self.config.mapping
        spaces = (self.source_space, self.target_space)
        if subspace is not None:
            spaces = tuple(
                StateSpace(sp.state_names, sp.angle_names, tuple(names))
                for sp, names in zip(spaces, subspace)
            )
        return InterStateMapping(
            *spaces,
            beta1=m.beta1,
            scale_subspace=m.scale_subspace,
            use_successors=m.use_successors,
            n_neighbors=m.n_neighbors,
        )

    def transferred_policy(self) -> TransferredPolicy:
        """Algorithm 3's estimator with the ``transfer`` parameters."""
        return transferred_policy(self.config)

    def guard(self) -> NegativeTransferGuard:
        """The negative-transfer guard with the ``guard`` parameters."""
        g = self.config.guard
        return NegativeTransferGuard(
            n_starts=g.n_starts, horizon=g.horizon, threshold=g.threshold, confidence=g.confidence
        )

    def evaluation_starts(self, seed: int) -> np.ndarray:
        """The run's evaluation start states in the target task (uniform in its box, or
        its own start distribution: a gymnasium env's ``reset()``)."""
        return self.target.sample_start_states(
            stream(seed, 0, _EVAL), self.config.evaluation.n_starts
        )

    def evaluate(
        self,
        system: System,
        policy: object,
        starts: np.ndarray,
        rng: np.random.Generator | None = None,
    ) -> dict:
        """``policy`` evaluated on ``system`` from ``starts`` over the evaluation horizon
        (``horizon``), with the discounted return at ``gamma``; ``rng`` (e.g.
        ``evaluation_noise(seed, n)``) is needed if ``system`` is noisy."""
        return evaluate_policy(
            system, policy, starts, self.horizon(system), rng=rng, gamma=self.config.gamma
        )


def learn_source_policy(
    setup: Setup, seed: int, callback: Callable[[int, int, float, np.ndarray], None] | None = None
) -> FittedValueIterationTransfer:
    """pi1*: Algorithm 4 from a random prior on the source task; returns the fitted FVI."""
    fvi = setup.alg4("source")
    prior = RandomPolicy(setup.source.actions, seed=stream(seed, 0, _SOURCE_PRIOR).integers(2**63))
    monitor = setup.monitor(setup.source, seed) if fvi.policy_test else None
    return fvi.fit(
        setup.source,
        prior,
        setup.config.source.fvi_samples,
        rng=stream(seed, 0, _SOURCE),
        callback=callback,
        monitor=monitor,
        noise_rng=stream(seed, 0, _SOURCE_NOISE),
    )


def evaluate_source(setup: Setup, fvi: FittedValueIterationTransfer, seed: int) -> dict[str, Any]:
    """pi1* evaluated on the source task from the run's evaluation start states."""
    starts = setup.source.sample_start_states(
        stream(seed, 0, _EVAL), setup.config.evaluation.n_starts
    )
    return setup.evaluate(setup.source, fvi.policy_, starts, rng=evaluation_noise(seed, 0))


def random_prior(setup: Setup, n: int, seed: int) -> RandomPolicy:
    """The no-transfer prior of Algorithm 4: uniformly random target actions."""
    return RandomPolicy(setup.target.actions, seed=stream(seed, n, _RANDOM_PRIOR).integers(2**63))


def uniform_samples(setup: Setup, n: int, seed: int) -> np.ndarray:
    """The ``uniform`` arm's f = n initial samples: states uniform in the target's box
    (Algorithm 1, line 1: "randomly sample m states from the MDP")."""
    return setup.target.sample_states(stream(seed, n, _UNIFORM), n)


def learn_chi(setup: Setup, n: int, seed: int) -> InterStateMapping:
    """chi from n random transitions of each task (Algorithm 2)."""
    S1, _, S1n = setup.source.sample_transitions(chi_stream(seed, n, "source"), n)
    S2, _, S2n = setup.target.sample_transitions(chi_stream(seed, n, "target"), n)
    return fit_chi(setup, S1, S1n, S2, S2n, seed)


def fit_chi(
    setup: Setup,
    S1: np.ndarray,
    S1_next: np.ndarray,
    S2: np.ndarray,
    S2_next: np.ndarray,
    seed: int,
    source: object = None,
    target: object = None,
) -> InterStateMapping:
    """Algorithm 2 on given transitions ((n1, d1) and (n2, d2) states and successors).

    With ``mapping.subspace: auto`` the common subspace is first found from the same
    transitions (``SubspaceSearch``, its shuffles from the stream (seed, n2, subspace
    stage), n2 = the target transitions given); ``source`` / ``target``
    are the tasks' descriptions or Systems (default: the setup's systems).  The search's
    diagnostics are then in ``chi.subspace_search_`` and ``chi.diagnostics()``.
    """
    if setup.config.mapping.subspace != "auto":
        return setup.mapping().fit(S1, S1_next, S2, S2_next)
    shuffle_seed = int(stream(seed, np.shape(S2)[0], _SUBSPACE).integers(2**31))
    search = SubspaceSearch(seed=shuffle_seed).fit(
        setup.source if source is None else source,
        setup.target if target is None else target,
        S1,
        S1_next,
        S2,
        S2_next,
    )
    chi = setup.mapping(subspace=search.subspace_).fit(S1, S1_next, S2, S2_next)
    chi.subspace_search_ = search.diagnostics()
    return chi


def transferred_policy(config: ExperimentConfig) -> TransferredPolicy:
    """Algorithm 3's estimator with ``config.transfer``'s parameters (unfitted): also what
    rebuilds pi_tr from its published pairs (``fit_pairs``) with the same predictions."""
    t = config.transfer
    return TransferredPolicy(beta2=t.beta2, n_neighbors=t.n_neighbors)


def learn_pi_tr(
    setup: Setup, chi: InterStateMapping, source_policy: Policy, n: int, seed: int
) -> TransferredPolicy:
    """pi_tr from n random target states (Algorithm 3)."""
    states = setup.target.sample_states(stream(seed, n, _PI_TR), n)
    return setup.transferred_policy().fit(chi, source_policy, setup.source, setup.target, states)


def learn_model(setup: Setup, S: np.ndarray, A: np.ndarray, S_next: np.ndarray) -> LearnedSystem:
    """The target task with dynamics learned from transitions (n, d), (n,), (n, d): what
    ``run_arm(model=...)`` plans on when the target is known only from data (the reward
    and the action set stay the task's)."""
    return LearnedSystem(setup.target, LearnedDynamics.for_system(setup.target).fit(S, A, S_next))


def check_transfer(
    setup: Setup, pi_tr: Policy, n: int, seed: int, model: System | None = None
) -> NegativeTransferGuard:
    """The negative-transfer guard's verdict on ``pi_tr`` against a random prior, rolled
    out on ``model`` (default: the target; with process noise the roll-outs sample it, the
    same noise for both policies; a learned model is noise-free).  The random policy has
    its own stream: the no-transfer arm's samples stay as they are."""
    rng = stream(seed, n, _GUARD)
    baseline = RandomPolicy(setup.target.actions, seed=rng.integers(2**63))
    return setup.guard().fit(setup.target if model is None else model, pi_tr, baseline, rng)


def run_arm(
    setup: Setup,
    prior: Policy | None,
    n: int,
    seed: int,
    eval_starts: np.ndarray,
    callback: Callable[[int, int, float, np.ndarray], None] | None = None,
    initial_samples: np.ndarray | None = None,
    monitor: Monitor | None = None,
    model: System | None = None,
) -> dict[str, Any]:
    """Algorithm 1 on the prior's n samples and Algorithm 4 from them; evaluated.

    ``prior`` is a policy whose roll-outs give the samples, or None with
    ``initial_samples`` (the ``uniform`` arm).  ``model`` is the system Algorithms 1
    and 4 plan on — backups, the prior's and the greedy roll-outs — (default: the true
    ``setup.target``; e.g. a ``dynamics_model.LearnedSystem``); the policies are always
    evaluated on the true ``setup.target``.  ``monitor`` defaults to the run's, on
    ``model`` (what a learner without the real system can watch).  With process noise
    the roll-outs draw from the (seed, n) noise streams, the same for every arm.
    """
    planner = setup.target if model is None else model
    L = setup.config.fvi.rollout_length
    starts = setup.target.sample_states(stream(seed, n, _STARTS), -(-n // L))
    monitor = setup.monitor(planner, seed) if monitor is None else monitor
    alg4 = setup.alg4("target")
    alg4.fit(
        planner,
        prior,
        n,
        starts=starts,
        callback=callback,
        initial_samples=initial_samples,
        monitor=monitor,
        noise_rng=stream(seed, n, _ROLLOUT_NOISE),
    )
    alg1 = FittedValueIteration(**setup.fvi_kwargs("target")).fit(
        planner, alg4.prior_samples_, features=alg4.prior_features_, rewards=alg4.prior_rewards_
    )
    t0 = time.perf_counter()
    e1 = setup.evaluate(setup.target, alg1.policy_, eval_starts, rng=evaluation_noise(seed, n))
    e4 = setup.evaluate(setup.target, alg4.policy_, eval_starts, rng=evaluation_noise(seed, n))
    evaluation_seconds = time.perf_counter() - t0
    return {
        "score_metric": setup.target.score_metric,
        "fixed_final_reward": e1["final_reward"],
        "fixed_mean_reward": e1["mean_reward"],
        "fixed_return": e1["return"],
        "fixed_discounted_return": e1["discounted_return"],
        "fixed_iterations": alg1.n_iter_,
        "fixed_seconds": alg1.fit_seconds_,
        "alg4_final_reward": e4["final_reward"],
        "alg4_mean_reward": e4["mean_reward"],
        "alg4_return": e4["return"],
        "alg4_discounted_return": e4["discounted_return"],
        "alg4_iterations": alg4.n_outer_,
        "alg4_backups": alg4.n_iter_,
        "alg4_seconds": alg4.fit_seconds_,
        "alg4_prior_seconds": alg4.prior_seconds_,
        "alg4_monitor_seconds": alg4.monitor_seconds_,
        "evaluation_seconds": evaluation_seconds,
        "alg4_converged": alg4.converged_,
        "alg4_stop_reason": alg4.stop_reason_,
        "alg4_monitor_rewards": [h["monitor_reward"] for h in alg4.history_],
        "alg4_round_seconds": [h["seconds"] for h in alg4.history_],
        "alg4_changed_shares": [h["changed_share"] for h in alg4.history_],
        "psi_fixed": alg1.psi_.tolist(),
        "psi_alg4": alg4.psi_.tolist(),
    }


def transfer_overhead_seconds(row: Mapping[str, Any]) -> float:
    """Seconds an arm spends before its first Algorithm 4 round beyond its prior's
    sampling: chi and pi_tr for the transfer and guarded arms, plus the guard's roll-outs
    for the guarded one (the graph's fvi_transfer with guard.enabled); 0 for the others.
    They are spent whether or not pi_tr is then used."""
    if row["arm"] not in ("transfer", "guarded"):
        return 0.0
    return row.get("pi_tr_seconds", 0.0) + row.get("guard_seconds", 0.0)


def add_near_optimal(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Fill ``alg4_rounds_to_near_optimal`` / ``alg4_seconds_to_near_optimal`` (None when
    never reached) and ``near_optimal_reference`` in the arm rows of one experiment, seed
    and sample count, against the best monitor reward any of them reached.

    Seconds are the arm's whole cost up to that round: sampling by its prior and the
    rounds, plus building chi and pi_tr (``pi_tr_seconds``) for the transfer arm, and
    the guard's roll-outs (``guard_seconds``) where a row has them (the guarded arm).
    """
    reference = near_optimal_reference([r["alg4_monitor_rewards"] for r in rows])
    for r in rows:
        rounds, seconds = time_to_near_optimal(
            r["alg4_monitor_rewards"], r["alg4_round_seconds"], reference
        )
        extra = transfer_overhead_seconds(r)
        r["near_optimal_reference"] = reference
        r["alg4_rounds_to_near_optimal"] = rounds
        r["alg4_seconds_to_near_optimal"] = None if seconds is None else seconds + extra
        r["alg4_total_seconds"] = r["alg4_seconds"] + extra
    return rows


def run_seed(
    config: ExperimentConfig | Mapping[str, Any] | str,
    seed: int,
    sample_counts: Sequence[int],
    arms: Sequence[str] = ARMS,
) -> list[dict[str, Any]]:
    """All sample counts and arms of one experiment and seed: a list of row dicts.

    ``config``: an ``ExperimentConfig`` (or its nested dict)."""
    unknown = [a for a in arms if a not in ARMS]
    if unknown or not arms:
        raise ValueError(f"arms: expected a non-empty subset of {ARMS}, got {list(arms)}")
    setup = Setup.from_config(config)
    _import_lazy_modules()
    t0 = time.perf_counter()
    src = learn_source_policy(setup, seed)
    src_eval = evaluate_source(setup, src, seed)
    source_info = {
        "source_final_reward": src_eval["final_reward"],
        "source_mean_reward": src_eval["mean_reward"],
        "source_return": src_eval["return"],
        "source_score": src_eval["score"],
        "source_iterations": src.n_iter_,
        "source_seconds": time.perf_counter() - t0,
    }
    eval_starts = setup.evaluation_starts(seed)
    monitor = setup.monitor(setup.target, seed)
    rows = []
    for n in sample_counts:
        t1 = time.perf_counter()
        chi = learn_chi(setup, n, seed)
        pi_tr = learn_pi_tr(setup, chi, src.policy_, n, seed)
        pi_tr_seconds = time.perf_counter() - t1
        pi_tr_eval = setup.evaluate(
            setup.target, pi_tr, eval_starts, rng=evaluation_noise(seed, n)
        )
        common = {
            "experiment": setup.name,
            "seed": int(seed),
            "samples": int(n),
            **source_info,
            "chi_matched_fraction": chi.matched_fraction_,
            "chi_matched_distance_mean": chi.diagnostics()["matched_distance_mean"],
            "chi_source_subspace": list(chi.source_space.subspace),
            "chi_target_subspace": list(chi.target_space.subspace),
            "pi_tr_accepted_fraction": pi_tr.accepted_fraction_,
            "pi_tr_final_reward": pi_tr_eval["final_reward"],
            "pi_tr_mean_reward": pi_tr_eval["mean_reward"],
            "pi_tr_return": pi_tr_eval["return"],
            "pi_tr_seconds": pi_tr_seconds,
        }
        priors = {
            "transfer": (pi_tr, None),
            "no_transfer": (random_prior(setup, n, seed), None),
            "uniform": (None, uniform_samples(setup, n, seed)),
        }
        results, arm_rows = {}, []
        for arm in arms:
            guard, runs = None, arm
            if arm == "guarded":
                # the guarded arm *is* the transfer or the no-transfer arm (same streams),
                # so an arm already run is reused rather than run again
                guard = check_transfer(setup, pi_tr, n, seed)
                runs = "transfer" if guard.accepted_ else "no_transfer"
            if runs not in results:
                prior, initial = priors[runs]
                results[runs] = run_arm(
                    setup, prior, n, seed, eval_starts, initial_samples=initial, monitor=monitor
                )
            row = {**common, "arm": arm, **results[runs]}
            if guard is not None:
                row.update(guard.diagnostics(), guard_chose=runs)
            arm_rows.append(row)
        rows += add_near_optimal(arm_rows)
    return rows


def _import_lazy_modules():
    """Import what the core imports on first use (to keep the nodes' start-up short), so
    that a seed's timings do not depend on whether it ran first in its process: the
    first chi + pi_tr build of a grid worker otherwise carried scipy.spatial's import
    (~0.2 s, as much as the build itself), charged to the transfer arm of one seed."""
    import scipy.linalg  # noqa: F401
    import scipy.spatial  # noqa: F401
    import scipy.special  # noqa: F401


_BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _run_job(job, catch=False):
    """``run_seed(*job)`` as (rows, None); with ``catch`` a failure is (None, its line)."""
    if not catch:
        return run_seed(*job), None
    try:
        return run_seed(*job), None
    except Exception as exc:  # noqa: BLE001 - one seed's failure is reported, not fatal
        return None, job_failure(exc)


# what run_seed was doing when it failed, by the function it had called
_STAGES = {
    "from_config": "setting up",
    "learn_source_policy": "pi1* (source FVI)",
    "evaluate_source": "pi1*'s evaluation",
    "learn_chi": "chi (Algorithm 2)",
    "learn_pi_tr": "pi_tr (Algorithm 3)",
    "check_transfer": "the guard",
    "run_arm": "Algorithm 4",
}


def job_failure(exc: BaseException) -> str:
    """One line for an exception out of ``run_seed``: where it was (the sample count, the
    stage, the arm) and what (its type and message), e.g. ``n=1000, pi_tr (Algorithm 3):
    ValueError: beta2: no target state has a successor within ...``."""
    text = " ".join(str(exc).split())
    what = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
    tb = exc.__traceback__
    while tb is not None and tb.tb_frame.f_code is not run_seed.__code__:
        tb = tb.tb_next
    if tb is None or tb.tb_next is None:
        return what
    called, local = tb.tb_next.tb_frame.f_code.co_name, tb.tb_frame.f_locals
    where = [f"n={local['n']}"] if "n" in local else []
    where.append(_STAGES.get(called, called))
    if called in ("run_arm", "check_transfer"):  # 'arm' is current only inside the arm loop
        where.append(f"arm {local.get('arm')}")
    return f"{', '.join(where)}: {what}"


@dataclass
class GridRun:
    """What a grid ended with (``run_grid_jobs``): per (experiment, seed) job of ``jobs``
    (in the grid's order) its rows if it finished, its one line if it failed; the jobs in
    neither were not run (``interrupted``: Ctrl-C)."""

    jobs: list[tuple[str, int]]
    rows: dict[tuple[str, int], list[dict[str, Any]]]
    failures: dict[tuple[str, int], str]
    interrupted: bool = False

    @property
    def missing(self) -> list[tuple[str, int]]:
        """The jobs without rows: failed or not run."""
        return [job for job in self.jobs if job not in self.rows]

    def all_rows(self) -> list[dict[str, Any]]:
        """The finished jobs' rows, ordered by experiment, seed, samples, arm."""
        return [row for job in self.jobs for row in self.rows.get(job, ())]


def run_grid(
    experiments: Sequence[ExperimentConfig | Mapping[str, Any] | str],
    seeds: int | Sequence[int],
    sample_counts: Sequence[int],
    workers: int | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> list[dict[str, Any]]:
    """Run ``run_seed`` for every experiment and seed, in ``workers`` processes.

    experiments : names or paths of parameter files, ``ExperimentConfig``s or their
        nested dicts.
    seeds : iterable of ints.
    progress : optional callable(done, total, label) called as jobs finish.
    Returns the list of all rows, ordered by experiment, seed, samples, arm.  The first
    seed that fails raises its exception (``run_grid_jobs`` goes on with the others); a
    Ctrl-C stops the workers and raises KeyboardInterrupt.
    """
    _, jobs = _grid_jobs(experiments, seeds, sample_counts)
    results = {}

    def finished(i, result, done):
        results[i] = result[0]
        if progress:
            progress(done, len(jobs), f"{jobs[i][0].experiment} seed {jobs[i][1]}")

    if _run_jobs(jobs, range(len(jobs)), workers, finished, catch=False):
        raise KeyboardInterrupt
    return [row for i in range(len(jobs)) for row in results[i]]


def run_grid_jobs(
    experiments: Sequence[ExperimentConfig | Mapping[str, Any] | str],
    seeds: int | Sequence[int],
    sample_counts: Sequence[int],
    workers: int | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    failed: Callable[[str, int, str], None] | None = None,
    done: Mapping[tuple[str, int], list[dict[str, Any]]] | None = None,
) -> GridRun:
    """``run_grid`` that goes on when a seed fails and stops cleanly on Ctrl-C.

    A job is one experiment and seed (all its sample counts and arms).  ``failed``:
    optional callable(experiment, seed, line) called when a job fails (its exception as
    one line, ``job_failure``); the others go on.  A KeyboardInterrupt stops the workers
    (no process is left) and returns what finished, ``interrupted`` set.  ``done``:
    {(experiment, seed): rows} of jobs finished before (a resumed grid); they are taken
    as they are, not run.  The experiments' names must differ (they name the jobs).
    """
    params, jobs = _grid_jobs(experiments, seeds, sample_counts)
    names = [p.experiment for p in params]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"experiments: more than one is named {twice}")
    run = GridRun([(p.experiment, s) for p, s, _ in jobs], {}, {})
    for key in run.jobs:
        if done and key in done:
            run.rows[key] = list(done[key])
    todo = [i for i, key in enumerate(run.jobs) if key not in run.rows]

    def finished(i, result, count):
        rows, failure = result
        key = run.jobs[i]
        if failure is None:
            run.rows[key] = rows
        else:
            run.failures[key] = failure
            if failed:
                failed(*key, failure)
        if progress:
            state = "done" if failure is None else "FAILED"
            progress(count, len(todo), f"{key[0]} seed {key[1]} {state}")

    run.interrupted = _run_jobs(jobs, todo, workers, finished, catch=True)
    return run


def _grid_jobs(experiments, seeds, sample_counts):
    sample_counts = [positive_int("samples", n) for n in sample_counts]
    params = [_as_config(e) for e in experiments]
    jobs = [(p, int(s), sample_counts) for p in params for s in seeds]
    if not jobs:
        raise ValueError("seeds: at least one seed and one experiment are needed")
    return params, jobs


def _run_jobs(jobs, todo, workers, finished, catch):
    """Run ``jobs[i]`` for i in ``todo``, calling finished(i, (rows, failure), count) as
    each ends; True if a KeyboardInterrupt stopped it (then no worker is left running).
    Without ``catch`` a job's exception is raised (after the workers are stopped)."""
    todo = list(todo)
    if not todo:
        return False
    workers = workers or min(len(todo), os.cpu_count() or 1)
    count = 0
    if workers <= 1:
        try:
            for i in todo:
                result = _run_job(jobs[i], catch)
                count += 1
                finished(i, result, count)
        except KeyboardInterrupt:
            return True
        return False
    # imported here: a node process (every one imports this module) never runs a pool
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from multiprocessing import active_children, get_context

    # the costliest experiment's jobs first, so that the cheap ones fill the gaps at the end
    order = sorted(todo, key=lambda i: -_job_cost(jobs[i][0]))
    before = set(active_children())
    # one BLAS thread per worker: with a process per core, OpenBLAS's own threads only
    # oversubscribe the cores (measured: the grid ran 2x slower).  The variables must be
    # set before numpy loads, hence fresh (spawned) worker processes.  SIGINT is ignored
    # while they are spawned, so that they inherit it from the start (CPython then never
    # installs its KeyboardInterrupt handler): a Ctrl-C to the process group is the
    # parent's to handle, and a worker prints no traceback of its own.
    saved = {k: os.environ.get(k) for k in _BLAS_THREADS}
    os.environ.update({k: "1" for k in _BLAS_THREADS})
    with _sigint_ignored():
        pool = ProcessPoolExecutor(
            max_workers=workers, mp_context=get_context("spawn"), initializer=_ignore_sigint
        )
        try:
            futures = {pool.submit(_run_job, jobs[i], catch): i for i in order}
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    interrupted = False
    try:
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                result = fut.result()
            except Exception as exc:
                if not catch:
                    raise
                result = None, job_failure(exc)  # e.g. a worker killed: BrokenProcessPool
            count += 1
            finished(i, result, count)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        with _sigint_ignored():  # a second Ctrl-C must not cut the clean-up short
            pool.shutdown(wait=False, cancel_futures=True)
            # the running jobs cannot be cancelled: their workers are stopped instead
            for proc in set(active_children()) - before:
                proc.terminate()
                proc.join()
            pool.shutdown(wait=True)
    return interrupted


def _ignore_sigint():
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextmanager
def _sigint_ignored():
    """SIGINT ignored inside (where the main thread can change it; else nothing)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _as_config(e):
    if isinstance(e, ExperimentConfig):
        return e
    if isinstance(e, dict):
        return ExperimentConfig.from_dict(e)
    return ExperimentConfig.from_yaml(e)


def _job_cost(config):
    """Relative cost of one seed: backups and roll-outs scale with features x actions."""
    target = make_system(**config.target.system)
    return Features.for_system(config.target.features, target).n_features * target.n_actions


METRICS = (
    "fixed_final_reward",
    "fixed_mean_reward",
    "fixed_return",
    "fixed_discounted_return",
    "alg4_final_reward",
    "alg4_mean_reward",
    "alg4_return",
    "alg4_discounted_return",
    "alg4_iterations",
    "alg4_seconds",
    "alg4_total_seconds",
    "pi_tr_final_reward",
    "pi_tr_mean_reward",
    "pi_tr_return",
    "chi_matched_fraction",
    "pi_tr_accepted_fraction",
    "pi_tr_seconds",
)


NEAR_OPTIMAL_METRICS = ("alg4_rounds_to_near_optimal", "alg4_seconds_to_near_optimal")


def score_metric(rows: Sequence[Mapping[str, Any]]) -> str:
    """The target's score metric of an experiment's rows (``final_reward`` for the paper's
    tasks and for rows written before the key existed)."""
    return next((r["score_metric"] for r in rows if "score_metric" in r), "final_reward")


def paired_metrics(metric: str) -> tuple[str, ...]:
    """What ``paired_differences`` compares by default: A1's and A4's score and rounds."""
    return (f"fixed_{metric}", f"alg4_{metric}", "alg4_iterations")


def _stat(values):
    mean, half = confidence_interval(values) if values else (None, None)
    return {"mean": mean, "ci95": half}


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per experiment/samples/arm: mean and 95% CI half-width over seeds of every metric;
    for the near-optimal times the same over the runs that reached it, with ``reached``
    (how many did) and ``stop_reasons`` (counts)."""
    groups = {}
    for r in rows:
        groups.setdefault((r["experiment"], r["samples"], r["arm"]), []).append(r)
    out = []
    for (exp, n, arm), rs in groups.items():
        entry = {
            "experiment": exp,
            "samples": n,
            "arm": arm,
            "seeds": len(rs),
            "score_metric": score_metric(rs),
        }
        for m in METRICS:
            entry[m] = _stat([r[m] for r in rs if m in r])
        for m in NEAR_OPTIMAL_METRICS:
            entry[m] = _stat([r[m] for r in rs if r.get(m) is not None])
        entry["reached"] = sum(r.get(NEAR_OPTIMAL_METRICS[0]) is not None for r in rs)
        reasons = [r["alg4_stop_reason"] for r in rs]
        entry["stop_reasons"] = {k: reasons.count(k) for k in sorted(set(reasons))}
        if arm == "guarded":
            entry["guard_accepted"] = sum(bool(r["guard_accepted"]) for r in rs)
            entry["guard_score"] = _stat([r["guard_score"] for r in rs])
        out.append(entry)
    return out


def _paired_rows(rows, arm, baselines):
    """(experiment, samples, baseline, [(arm row, baseline row) per seed both have])."""
    by = {(r["experiment"], r["samples"], r["arm"], r["seed"]): r for r in rows}
    for exp, n in dict.fromkeys((r["experiment"], r["samples"]) for r in rows):
        seeds = sorted({r["seed"] for r in rows if (r["experiment"], r["samples"]) == (exp, n)})
        for base in baselines:
            pairs = [
                (by[(exp, n, arm, s)], by[(exp, n, base, s)])
                for s in seeds
                if (exp, n, arm, s) in by and (exp, n, base, s) in by
            ]
            if pairs:
                yield exp, n, base, pairs


def paired_differences(
    rows: list[dict[str, Any]],
    arm: str = "transfer",
    baselines: Sequence[str] = ("no_transfer", "uniform"),
    metrics: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """Per experiment/samples/baseline/metric: mean and 95% CI of ``arm`` - baseline over
    the seeds both have; ``metrics`` default: ``paired_metrics`` of the experiment's
    score metric."""
    out = []
    for exp, n, base, pairs in _paired_rows(rows, arm, baselines):
        chosen = (
            paired_metrics(score_metric([a for a, _ in pairs])) if metrics is None else metrics
        )
        for m in chosen:
            out.append(
                {
                    "experiment": exp,
                    "samples": n,
                    "arm": arm,
                    "baseline": base,
                    "metric": m,
                    "seeds": len(pairs),
                    **_stat([a[m] - b[m] for a, b in pairs]),
                }
            )
    return out


# the row fields of the time to near-optimal, by what near-optimal is measured against:
# 0.95 x the best monitor reward any arm of the seed reached (``add_near_optimal``) or
# 0.95 x the reference controller's (``reference.add_reference``)
NEAR_OPTIMAL_KEYS = {
    "best_arm": ("alg4_rounds_to_near_optimal", "alg4_seconds_to_near_optimal"),
    "reference": ("alg4_rounds_to_reference", "alg4_seconds_to_reference"),
}


def speedups(
    rows: list[dict[str, Any]],
    arm: str = "transfer",
    baselines: Sequence[str] = ("no_transfer", "uniform"),
    near_optimal: str = "best_arm",
) -> list[dict[str, Any]]:
    """The paired geometric-mean speed-up baseline time / ``arm`` time to a near-optimal
    policy, per experiment/samples/baseline, in rounds and in seconds, with its 95% CI
    (Student-t on the log ratios).  Only seeds where both runs reached a near-optimal
    policy enter the mean; ``reached_tl`` / ``reached_baseline`` count the seeds each
    reached it in (a run that never does is not counted as the cap; the restricted mean
    times of ``time_to_event.rmst_speedups`` count it at the budget).  ``near_optimal``:
    "best_arm" or "reference" (``NEAR_OPTIMAL_KEYS``; rows without those fields are left
    out), named in each entry."""
    if near_optimal not in NEAR_OPTIMAL_KEYS:
        raise ValueError(
            f"near_optimal: expected one of {list(NEAR_OPTIMAL_KEYS)}, got {near_optimal!r}"
        )
    keys = NEAR_OPTIMAL_KEYS[near_optimal]
    rows = [r for r in rows if keys[0] in r]
    out = []
    for exp, n, base, pairs in _paired_rows(rows, arm, baselines):
        for metric, key in zip(("rounds", "seconds"), keys):
            logs = [
                np.log(b[key] / a[key])
                for a, b in pairs
                if a[key] is not None and b[key] is not None
            ]
            entry = {
                "experiment": exp,
                "samples": n,
                "baseline": base,
                "metric": metric,
                "near_optimal": near_optimal,
                "seeds": len(pairs),
                "both_reached": len(logs),
                "reached_tl": sum(a[key] is not None for a, _ in pairs),
                "reached_baseline": sum(b[key] is not None for _, b in pairs),
                "geomean": None,
                "ci95_low": None,
                "ci95_high": None,
            }
            if logs:
                mean, half = confidence_interval(logs)
                entry["geomean"] = float(np.exp(mean))
                if half == half:  # one pair has no interval
                    entry["ci95_low"] = float(np.exp(mean - half))
                    entry["ci95_high"] = float(np.exp(mean + half))
            out.append(entry)
    return out
