"""A reference controller per experiment, independent of the arms: what "near-optimal" means.

Near-optimal (claim C2) is measured against a controller that does not come from any arm
of the run: its reward R_ref on the run's monitor states (the states every round of
Algorithm 4 is watched on, with the same horizon, noise and score), and a greedy policy is
near-optimal when its monitor reward is >= 0.95 x R_ref.  R_ref on the run's evaluation
start states is recorded next to it.

The controllers (all on the target's mean model, ties to the first action as
``GreedyPolicy``):

``grid_vi``            value iteration on a tensor grid with multilinear interpolation
                       (``GridValueIteration``), greedy on it:
                       pi(s) = argmax_a R(P(s, a)) + gamma W~(P(s, a)).
``lookahead_grid_vi``  the exhaustive discounted look-ahead over every action sequence of
                       ``depth`` steps, sum_t gamma^(t-1) r_t + gamma^depth W~(s_depth),
                       with the grid's W~ at the leaves (``LookaheadController``).
``lookahead``          the same look-ahead without a leaf value: a task with no grid in
                       ``REFERENCE_SPECS`` (a weaker reference; its kind says so).

The grid iterates on W(s) = max_a V*(P(s, a)) at the nodes, with the reward evaluated
exactly at every successor and only W interpolated,
    W(g) = max_a [ R(P(g, a)) + gamma W~(P(g, a)) ],   V*(s) = R(s) + gamma W~(s),
so that the mass task's small goal is not smeared (scripts/feature_study.py, docs/features.md
section 1).  How exact: the controller's reward on the monitor / evaluation states of seeds
0-2 (final reward, maximum 10), against another resolution and depth:

* mass (``grid_vi``, 81 x 61 x 21 x 21 nodes): 10.0 / 10.0 on every seed, the same with
  a look-ahead of depth 2 on the grid (depth 3: 9.9-10.0 / 9.92-9.98); on 51 x 46 x 16 x
  16 nodes only 9.7-9.9 (depth 2 there: ~8): the coarse grid is not exact enough.
  docs/features.md: 9.993 +- 0.029 on the evaluation starts of seeds 100-102.
* cart-pole (``lookahead_grid_vi``, depth 4, 60 x 41 x 15 x 15 nodes): 9.963-9.970 /
  9.965-9.967; on 36 x 31 x 11 x 11 nodes 9.962-9.966, at depth 6 9.971-9.974 /
  9.967-9.970 (R_ref moves by <= 0.005); greedy on the grid alone (depth 1) only
  9.82-9.94.  The exhaustive look-ahead without a leaf value needs depth >= 10 to swing
  up at all (9.60 on seed 0's monitor states at depth 10, 40 s for 200 states).

Results are cached as JSON (never pickle) under ``cache_dir()``: the grid's W keyed by
the target system's parameters, gamma and the grid; each reward keyed by the controller,
the states (their SHA-256), the horizon, the seed and the role.  Nothing here imports ROS.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy import sparse

from ._validation import as_batch, positive_int
from .evaluation import time_to_near_optimal
from .experiment import Setup, evaluation_noise, transfer_overhead_seconds
from .policies import paper_form, successor_rewards

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

    from .config import ExperimentConfig
    from .systems import System

REFERENCE_VERSION = 1  # part of every cache key: bump when a controller's numbers change
NEAR_OPTIMAL_KIND = "best_arm"  # what a row's ``near_optimal_reference`` is (0.95 x R*)
LEAVES_PER_BATCH = 2**19  # look-ahead leaves held at once (states are batched to fit)
FALLBACK_LEAVES = 64  # look-ahead without a grid: the deepest tree with <= this many leaves


@dataclass(frozen=True)
class ReferenceSpec:
    """How a task's reference controller is built.

    Parameters
    ----------
    depth : int >= 1
        Look-ahead depth (1 with a grid: greedy on the grid's value).
    box : tuple of (low, high) or None per state variable, optional
        The grid's extent (None: an angle, periodic on [-pi, pi)); outside it states are
        clamped.  None: no grid (a look-ahead without a leaf value).
    counts : tuple of int, optional
        Grid nodes per variable (>= 2 each).
    tol : float
        Value iteration stops at max |Delta W| <= tol.
    max_iter : int
        Cap on value-iteration sweeps.
    """

    depth: int = 1
    box: tuple | None = None
    counts: tuple | None = None
    tol: float = 1e-6
    max_iter: int = 1000

    @property
    def kind(self) -> str:
        """``grid_vi``, ``lookahead_grid_vi`` or ``lookahead`` (see the module)."""
        if self.box is None:
            return "lookahead"
        return "grid_vi" if self.depth == 1 else "lookahead_grid_vi"

    def to_dict(self) -> dict[str, Any]:
        """The spec as JSON-able values, with its ``kind``."""
        d = asdict(self)
        d["box"] = None if self.box is None else [None if b is None else list(b) for b in self.box]
        d["counts"] = None if self.counts is None else list(self.counts)
        return {"kind": self.kind, **d}


# per target system kind; boxes wider than the sampling boxes where the dynamics leave them
REFERENCE_SPECS: dict[str, ReferenceSpec] = {
    "double_mass": ReferenceSpec(
        depth=1,
        box=((-1.5, 3.5), (-4.5, 4.5), (-1.5, 3.5), (-4.5, 4.5)),
        counts=(81, 61, 21, 21),
    ),
    "cartpole": ReferenceSpec(
        depth=4,
        box=(None, (-10.0, 10.0), (-2.5, 2.5), (-5.0, 5.0)),
        counts=(60, 41, 15, 15),
    ),
}


def default_spec(system: System) -> ReferenceSpec:
    """``REFERENCE_SPECS[system.kind]``, else a look-ahead without a leaf value as deep as
    ``FALLBACK_LEAVES`` leaves per state allow (at least 1)."""
    spec = REFERENCE_SPECS.get(system.kind)
    if spec is not None:
        return spec
    depth = max(1, int(math.floor(math.log(FALLBACK_LEAVES) / math.log(max(2, system.n_actions)))))
    return ReferenceSpec(depth=depth)


class TensorGrid:
    """A tensor grid on a box with multilinear interpolation (periodic along angles).

    Parameters
    ----------
    box : sequence of (low, high) or None per variable (None: an angle on [-pi, pi),
        K nodes at -pi + 2 pi k / K).
    counts : sequence of int >= 2, nodes per variable.
    """

    def __init__(self, box: Sequence[tuple | None], counts: Sequence[int]):
        if len(box) != len(counts):
            raise ValueError(f"box, counts: {len(box)} and {len(counts)} variables differ")
        self.box = tuple(None if b is None else (float(b[0]), float(b[1])) for b in box)
        self.counts = tuple(positive_int("counts", k, minimum=2) for k in counts)
        for b in self.box:
            if b is not None and not b[1] > b[0]:
                raise ValueError(f"box: expected low < high per variable, got {b}")
        self.size = int(np.prod(self.counts))
        self.strides = np.cumprod((self.counts[1:] + (1,))[::-1])[::-1].astype(np.int64)
        self.axes = [
            -np.pi + 2 * np.pi * np.arange(k) / k if b is None else np.linspace(b[0], b[1], k)
            for b, k in zip(self.box, self.counts)
        ]

    @property
    def dim(self) -> int:
        return len(self.counts)

    def nodes(self) -> np.ndarray:
        """Every node (size, d), in the order of the value vector (C order)."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=1)

    def interpolation(self, X: ArrayLike) -> sparse.csr_matrix:
        """The sparse (n, size) matrix M with M @ W = the multilinear interpolation of the
        node values W at the points X (n, d); 2^d entries per row."""
        X = as_batch("X", X, self.dim)
        n, d = X.shape
        base = np.empty((n, d), dtype=np.int64)
        frac = np.empty((n, d))
        for i, (b, k) in enumerate(zip(self.box, self.counts)):
            if b is None:
                u = np.mod(X[:, i] + np.pi, 2 * np.pi) / (2 * np.pi / k)
                j = np.minimum(np.floor(u).astype(np.int64), k - 1)
            else:
                u = (np.clip(X[:, i], b[0], b[1]) - b[0]) / ((b[1] - b[0]) / (k - 1))
                j = np.minimum(np.floor(u).astype(np.int64), k - 2)
            base[:, i], frac[:, i] = j, u - j
        corners = 2**d
        index_type = np.int32 if n * corners < 2**31 and self.size < 2**31 else np.int64
        cols = np.zeros((n, corners), dtype=np.int64)
        weights = np.ones((n, corners))
        for c in range(corners):
            for i, k in enumerate(self.counts):
                bit = (c >> (d - 1 - i)) & 1
                j = base[:, i] + bit
                if self.box[i] is None:
                    j %= k
                cols[:, c] += j * self.strides[i]
                weights[:, c] *= frac[:, i] if bit else 1.0 - frac[:, i]
        indptr = np.arange(0, n * corners + 1, corners, dtype=index_type)
        return sparse.csr_matrix(
            (weights.ravel(), cols.ravel().astype(index_type), indptr), shape=(n, self.size)
        )


class GridValueIteration:
    """Value iteration of a task of the paper's form (reward R(s), no terminal states) on
    a ``TensorGrid``: W(g) = max_a [R(P(g, a)) + gamma W~(P(g, a))] (see the module).

    Parameters
    ----------
    gamma : float in (0, 1), the discount.
    box, counts : the grid (``TensorGrid``).
    tol : float, stop at max |Delta W| <= tol.
    max_iter : int, cap on sweeps.

    Attributes (after ``fit``)
    --------------------------
    grid_ : TensorGrid.   W_ : (size,) node values.   n_iter_ : sweeps.
    residual_ : the last max |Delta W|.   fit_seconds_ : wall time of ``fit``.
    """

    def __init__(
        self,
        gamma: float,
        box: Sequence[tuple | None],
        counts: Sequence[int],
        tol: float = 1e-6,
        max_iter: int = 1000,
    ):
        if not 0 < gamma < 1:
            raise ValueError(f"gamma: expected a value in (0, 1), got {gamma}")
        self.gamma = float(gamma)
        self.grid_ = TensorGrid(box, counts)
        self.tol = float(tol)
        self.max_iter = positive_int("max_iter", max_iter)

    def fit(self, system: System) -> GridValueIteration:
        """Iterate on ``system``'s grid until ``tol``; returns self."""
        if not paper_form(system):
            raise ValueError(
                f"{system.kind}: grid value iteration needs a reward R(s) and no terminal "
                f"states (the paper's form)"
            )
        t0 = time.perf_counter()
        succ = system.successors(self.grid_.nodes())  # (A, G, d)
        rewards = [np.asarray(system.reward(s), dtype=np.float64) for s in succ]
        matrices = [self.grid_.interpolation(s) for s in succ]
        del succ
        W = np.zeros(self.grid_.size)
        delta = math.inf
        for it in range(1, self.max_iter + 1):  # noqa: B007 (kept as n_iter_)
            new = rewards[0] + self.gamma * (matrices[0] @ W)
            for r, m in zip(rewards[1:], matrices[1:]):
                np.maximum(new, r + self.gamma * (m @ W), out=new)
            delta = float(np.max(np.abs(new - W)))
            W = new
            if delta <= self.tol:
                break
        self.W_, self.n_iter_, self.residual_ = W, it, delta
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    def leaf_value(self, states: ArrayLike) -> np.ndarray:
        """W~(s) of states (n, d): (n,), the value after a state's own reward."""
        return self.grid_.interpolation(states) @ self.W_

    def value(self, system: System, states: ArrayLike) -> np.ndarray:
        """V*(s) = R(s) + gamma W~(s) of states (n, d): (n,)."""
        return np.asarray(system.reward(states)) + self.gamma * self.leaf_value(states)


class LookaheadController:
    """The exhaustive discounted look-ahead: pi(s) = the first action of the best of every
    action sequence of ``depth`` steps from s on the mean model.

    A sequence's value is sum_{t=1..depth} gamma^(t-1) r_t + gamma^depth leaf(s_depth),
    r_t = R(s_t) of the states reached for a task of the paper's form, else r(s, a, s')
    with nothing after a terminal state; ties go to the first action.  With depth 1 and
    a grid's ``leaf_value`` this is ``GreedyPolicy``'s rule on V* = R + gamma W~.

    Parameters
    ----------
    system : System, the model planned on.
    gamma : float, the discount.
    depth : int >= 1.
    leaf : callable (n, d) -> (n,), optional; the value after the last step (default 0).
    """

    def __init__(
        self,
        system: System,
        gamma: float,
        depth: int,
        leaf: Callable[[np.ndarray], np.ndarray] | None = None,
    ):
        self.system = system
        self.gamma = float(gamma)
        self.depth = positive_int("depth", depth)
        self.leaf = leaf

    def predict(self, states: ArrayLike) -> np.ndarray:
        """Actions (n,) for states (n, d)."""
        s = as_batch("states", states, self.system.state_dim)
        batch = max(1, LEAVES_PER_BATCH // self.system.n_actions**self.depth)
        return np.concatenate(
            [self._predict(s[i : i + batch]) for i in range(0, s.shape[0], batch)]
        )

    def _predict(self, s):
        sy, A, d = self.system, self.system.n_actions, self.system.state_dim
        plain = paper_form(sy)
        rewards, alive = [], []
        cur = s
        for _ in range(self.depth):  # level k holds A^k n states, index a_k N_(k-1) + parent
            succ = sy.successors(cur)  # (A, N, d)
            flat = succ.reshape(-1, d)
            if plain:
                rewards.append(np.asarray(sy.reward(flat), dtype=np.float64))
                alive.append(None)
            else:
                r, ok = successor_rewards(sy, cur, succ)
                rewards.append(r.ravel())
                alive.append(ok.ravel())
            cur = flat
        v = np.zeros(cur.shape[0]) if self.leaf is None else np.asarray(self.leaf(cur))
        for k in range(self.depth - 1, -1, -1):
            after = v if alive[k] is None else np.where(alive[k], v, 0.0)
            q = (rewards[k] + self.gamma * after).reshape(A, -1)
            if k == 0:
                return sy.actions[np.argmax(q, axis=0)]
            v = q.max(axis=0)


# -- cache ------------------------------------------------------------------------------
def cache_dir() -> str:
    """Where references are cached: ``$CST_ROS_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/cst_ros/reference``, else ``~/.cache/cst_ros/reference``."""
    own = os.environ.get("CST_ROS_CACHE_DIR")
    if own:
        return own
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "cst_ros", "reference")


def _canonical(obj):
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=float)


class ReferenceCache:
    """JSON documents keyed by a JSON-able dict (its SHA-256 names the file).

    Parameters
    ----------
    directory : str, optional (default ``cache_dir()``); ``False``: no cache (nothing is
        read or written).
    """

    def __init__(self, directory: str | bool | None = None):
        self.directory = None if directory is False else (directory or cache_dir())

    def _path(self, key):
        digest = hashlib.sha256(_canonical(key).encode()).hexdigest()[:32]
        return os.path.join(self.directory, f"{digest}.json")

    def get(self, key: Mapping[str, Any]) -> dict[str, Any] | None:
        """The document stored under ``key``, or None (none, unreadable, or another key)."""
        if self.directory is None:
            return None
        try:
            with open(self._path(key), encoding="utf-8") as f:
                doc = json.load(f)
        except (OSError, ValueError):
            return None
        return doc if _canonical(doc.get("key")) == _canonical(key) else None

    def put(self, key: Mapping[str, Any], doc: Mapping[str, Any]) -> None:
        """Store ``doc`` under ``key`` (written to a temporary file, then renamed)."""
        if self.directory is None:
            return
        os.makedirs(self.directory, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.directory, suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump({**doc, "key": key}, f, default=float)
            os.replace(tmp, self._path(key))
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise


def _encode(a):
    raw = np.ascontiguousarray(a, dtype="<f8").tobytes()
    return {
        "dtype": "<f8",
        "shape": list(np.shape(a)),
        "sha256": hashlib.sha256(raw).hexdigest(),
        "base64": base64.b64encode(raw).decode("ascii"),
    }


def _decode(doc):
    raw = base64.b64decode(doc["base64"])
    if hashlib.sha256(raw).hexdigest() != doc["sha256"]:
        raise ValueError("cached array: checksum mismatch")
    return np.frombuffer(raw, dtype="<f8").reshape(doc["shape"]).copy()


def _states_digest(states):
    return hashlib.sha256(np.ascontiguousarray(states, dtype="<f8").tobytes()).hexdigest()


def controller_key(system: System, gamma: float, spec: ReferenceSpec) -> dict[str, Any]:
    """The cache key of ``system``'s reference controller (its parameters, gamma, spec)."""
    return {
        "version": REFERENCE_VERSION,
        "system": {"kind": system.kind, "params": system.params()},
        "gamma": float(gamma),
        "spec": spec.to_dict(),
    }


def build_controller(
    system: System,
    gamma: float,
    spec: ReferenceSpec | None = None,
    cache: ReferenceCache | None = None,
) -> tuple[LookaheadController, dict[str, Any]]:
    """The reference controller of ``system`` and what it took.

    Parameters
    ----------
    system : System, the target task (its mean model).
    gamma : float, the discount.
    spec : ReferenceSpec, default ``default_spec(system)``.
    cache : ReferenceCache, where the grid's W is looked up and stored (default: none).

    Returns
    -------
    controller : LookaheadController
    info : dict with ``kind``, ``spec`` and for a grid ``nodes``, ``vi_iterations``,
        ``vi_residual``, ``vi_seconds`` and ``vi_cached``.
    """
    spec = default_spec(system) if spec is None else spec
    cache = cache or ReferenceCache(False)
    info = {"kind": spec.kind, "spec": spec.to_dict()}
    leaf = None
    if spec.box is not None:
        vi = GridValueIteration(gamma, spec.box, spec.counts, spec.tol, spec.max_iter)
        key = {**controller_key(system, gamma, spec), "what": "grid_value"}
        doc = cache.get(key)
        if doc is not None:
            vi.W_ = _decode(doc["W"])
            vi.n_iter_, vi.residual_, vi.fit_seconds_ = (
                doc["iterations"],
                doc["residual"],
                doc["seconds"],
            )
        else:
            vi.fit(system)
            cache.put(
                key,
                {
                    "W": _encode(vi.W_),
                    "iterations": vi.n_iter_,
                    "residual": vi.residual_,
                    "seconds": vi.fit_seconds_,
                },
            )
        leaf = vi.leaf_value
        info.update(
            nodes=vi.grid_.size,
            vi_iterations=int(vi.n_iter_),
            vi_residual=float(vi.residual_),
            vi_seconds=float(vi.fit_seconds_),
            vi_cached=doc is not None,
        )
    return LookaheadController(system, gamma, spec.depth, leaf=leaf), info


def reference_rewards(
    config: ExperimentConfig | Setup,
    seeds: Sequence[int],
    cache: ReferenceCache | None = None,
    spec: ReferenceSpec | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """R_ref of one experiment per seed: the reference controller's score on the run's
    monitor states (as ``Setup.monitor``: the states, horizon and noise every round of
    Algorithm 4 is watched with) and on its evaluation start states
    (``Setup.evaluation_starts``, noise ``evaluation_noise(seed, 0)``).

    Parameters
    ----------
    config : ExperimentConfig (or a Setup).
    seeds : the seeds.
    cache : ReferenceCache, default ``ReferenceCache()`` (``cache_dir()``).
    spec : ReferenceSpec, default ``default_spec`` of the target.
    progress : callable(message), optional.

    Returns
    -------
    dict with ``experiment``, ``reference_kind``, ``round_cap`` (the target's
    ``fvi.max_outer``), ``controller`` (``build_controller``'s info, or the cached one),
    ``per_seed`` = {str(seed): {"monitor": R, "evaluation": R}}, ``monitor_mean``,
    ``evaluation_mean``, ``cached`` (rewards read from the cache) and ``seconds``.
    """
    t0 = time.perf_counter()
    setup = config if isinstance(config, Setup) else Setup.from_config(config)
    cache = ReferenceCache() if cache is None else cache
    system, gamma = setup.target, setup.config.gamma
    spec = default_spec(system) if spec is None else spec
    base = controller_key(system, gamma, spec)
    jobs = {}
    for seed in seeds:
        for role in ("monitor", "evaluation"):
            if role == "monitor":
                states = setup.monitor(system, seed).states
            else:
                states = setup.evaluation_starts(seed)
            jobs[(int(seed), role)] = {
                **base,
                "what": "reward",
                "role": role,
                "seed": int(seed),
                "states": _states_digest(states),
                "horizon": setup.horizon(system),
                "score_metric": getattr(system, "score_metric", "final_reward"),
            }
    found = {k: cache.get(key) for k, key in jobs.items()}
    missing = [k for k, doc in found.items() if doc is None]
    info = next((doc["controller"] for doc in found.values() if doc is not None), None)
    if missing:
        if progress:
            progress(f"{setup.name}: reference controller ({spec.kind}) ...")
        controller, info = build_controller(system, gamma, spec, cache)
        for seed, role in missing:
            if role == "monitor":
                value = setup.monitor(system, seed)(controller)[0]
            else:
                starts = setup.evaluation_starts(seed)
                noise = evaluation_noise(seed, 0)
                value = setup.evaluate(system, controller, starts, rng=noise)["score"]
            found[(seed, role)] = {"reward": float(value), "controller": info}
            cache.put(jobs[(seed, role)], found[(seed, role)])
    per_seed = {
        str(int(s)): {role: found[(int(s), role)]["reward"] for role in ("monitor", "evaluation")}
        for s in seeds
    }
    return {
        "experiment": setup.name,
        "reference_kind": spec.kind,
        "round_cap": int(setup.config.fvi.max_outer),
        "controller": info,
        "per_seed": per_seed,
        "monitor_mean": float(np.mean([v["monitor"] for v in per_seed.values()])),
        "evaluation_mean": float(np.mean([v["evaluation"] for v in per_seed.values()])),
        "cached": len(jobs) - len(missing),
        "seconds": time.perf_counter() - t0,
    }


def add_reference(
    rows: list[dict[str, Any]], references: Mapping[str, Mapping[str, Any]]
) -> list[dict[str, Any]]:
    """Fill the reference fields of rows (``references``: ``reference_rewards`` per
    experiment name): ``near_optimal_reference_kind`` ("best_arm": what the existing
    ``near_optimal_reference`` is), ``reference_kind``, ``reference_reward`` (R_ref on the
    monitor states), ``reference_evaluation_reward``, ``alg4_max_outer`` (the round cap),
    and ``alg4_rounds_to_reference`` / ``alg4_seconds_to_reference``: the first round whose
    monitor reward is >= 0.95 x R_ref (None if none is), its seconds counted as
    ``alg4_seconds_to_near_optimal`` are (chi, pi_tr and the guard included)."""
    for r in rows:
        ref = references[r["experiment"]]
        seed = ref["per_seed"][str(r["seed"])]
        rounds, seconds = time_to_near_optimal(
            r["alg4_monitor_rewards"], r["alg4_round_seconds"], seed["monitor"]
        )
        r["near_optimal_reference_kind"] = NEAR_OPTIMAL_KIND
        r["reference_kind"] = ref["reference_kind"]
        r["reference_reward"] = seed["monitor"]
        r["reference_evaluation_reward"] = seed["evaluation"]
        r["alg4_max_outer"] = ref["round_cap"]
        r["alg4_rounds_to_reference"] = rounds
        r["alg4_seconds_to_reference"] = (
            None if seconds is None else seconds + transfer_overhead_seconds(r)
        )
    return rows
