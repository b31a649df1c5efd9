"""Policy files: a learned policy that leaves the graph (docs/output-formats.md).

A policy file holds one policy of a run, pi_tr (Algorithm 3's LWR on its accepted pairs)
or the greedy policy of one Psi, with everything needed to rebuild it without the graph or
the bag: the target task's description as its simulator published it (so the file is
refused against any other task), the estimator's parameters (the feature set and the
discount, or pi_tr's LWR settings) and the arrays.  It is one JSON document (no pickle):
floats are written by ``repr``, so every float64 reads back bit for bit.

``build_policy`` makes the same objects the controller makes from the graph's messages:
pi_tr as ``TransferredPolicy(**params).fit_pairs(S, a, system.actions, system.space())``
(the transfer node's estimator, ``experiment.transferred_policy``), a greedy policy as
``GreedyPolicy(system, Features.for_system(features, system), psi, gamma)``; their actions
on any state are those of the graph's policies, bit for bit.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import InitVar, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ._validation import MAX_ABS, is_json_number, shown
from .features import Features, is_feature_set
from .policies import GreedyPolicy
from .task_description import TaskDescription
from .transferred_policy import TransferredPolicy

if TYPE_CHECKING:
    from .policies import Policy
    from .systems import System

FORMAT = "cst_ros.policy"  # the file's "format" field
VERSION = 1  # the file's "version"; load refuses any other by name
KINDS = ("pi_tr", "greedy")
# TransferredPolicy's parameters that change its actions (n_jobs does not)
PI_TR_PARAMS = ("beta2", "n_neighbors", "bandwidth", "ridge")
# what a policy's arrays are: name -> number of dimensions
ARRAYS = {"pi_tr": {"states": 2, "actions": 1}, "greedy": {"psi": 1}}
# the task description's keys that do not make another task: the run's labels, and the
# process noise (both policies act on the mean model P(s, a) alone)
RUN_KEYS = (
    "role",
    "subspace",
    "features",
    "seed",
    "samples",
    "transitions",
    "transition_layout",
    "run_id",
)
_FIELDS = ("format", "version", "name", "kind", "task", "params", "arrays", "provenance")
_MAX_NAME = 256


@dataclass(frozen=True)
class PolicyFile:
    """One learned policy with its task; validated when built (ValueError naming the field).

    name : the policy's name in its run: ``pi_tr`` or ``fvi:<node>`` (``best`` is resolved
        to one of them before a file is made).
    kind : ``pi_tr`` (Algorithm 3's LWR on its pairs) or ``greedy`` (a Psi's greedy policy).
    task : the target task's description as the run's simulator published it
        (``System.describe()`` plus role, subspace, features, ...).
    params : greedy: ``{"features": str, "gamma": float}``; pi_tr: ``PI_TR_PARAMS``.
    arrays : float64 arrays; pi_tr: ``states`` (m, d) and ``actions`` (m,) in the task's
        action set; greedy: ``psi`` (p,), p the feature set's size for the task.
    provenance : JSON values: run_id, bag, created (UTC ISO 8601), cst_ros version, score.
    path : where it was read from (not written; error messages name it).
    allow_modules : ``package.module:Class`` task kinds that may be imported to check the
        task's parameters (the caller's own; a file is data, as a message is).
    """

    name: str
    kind: str
    task: dict
    params: dict
    arrays: dict
    provenance: dict = field(default_factory=dict)
    path: str = field(default="", compare=False)
    allow_modules: InitVar[Sequence[str]] = ()

    def __post_init__(self, allow_modules: Sequence[str]) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {list(KINDS)}, got {shown(self.kind)}")
        if not isinstance(self.name, str) or not 0 < len(self.name) <= _MAX_NAME:
            raise ValueError(f"name must be a string of 1-{_MAX_NAME} characters")
        ok = self.name == "pi_tr" if self.kind == "pi_tr" else self.name.startswith("fvi:")
        if not ok or self.name == "fvi:":
            want = "'pi_tr'" if self.kind == "pi_tr" else "'fvi:<node>'"
            raise ValueError(f"name: a {self.kind} policy is named {want}, got {shown(self.name)}")
        if not isinstance(self.task, dict):
            raise ValueError(f"task must be a JSON object, got {shown(self.task)}")
        try:
            TaskDescription.from_dict(self.task, allow_modules=allow_modules)
        except ValueError as exc:
            raise ValueError(f"task: {exc}") from None
        if not isinstance(self.task.get("params"), dict):
            raise ValueError("task: 'params' (the system's constructor parameters) is missing")
        object.__setattr__(self, "params", _check_params(self.kind, self.params))
        object.__setattr__(self, "arrays", _check_arrays(self.kind, self.arrays, self))
        if not isinstance(self.provenance, dict):
            raise ValueError(f"provenance must be a JSON object, got {shown(self.provenance)}")
        _check_json("provenance", self.provenance)
        score = self.provenance.get("score")
        if score is not None and not is_json_number(score):
            raise ValueError(f"provenance.score must be a finite number or null, got {score!r}")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PolicyFile):
            return NotImplemented
        same = (self.name, self.kind, self.provenance) == (
            other.name,
            other.kind,
            other.provenance,
        )
        return (
            same
            and _canonical(self.task) == _canonical(other.task)
            and _canonical(self.params) == _canonical(other.params)
            and self.arrays.keys() == other.arrays.keys()
            and all(_same_bits(v, other.arrays[k]) for k, v in self.arrays.items())
        )

    def describe_task(self) -> str:
        """The file's task in one phrase: kind (state names; actions [...])."""
        return _task_phrase(self.task)

    def to_json(self) -> dict[str, Any]:
        """The file's JSON object (arrays as nested lists)."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "name": self.name,
            "kind": self.kind,
            "task": self.task,
            "params": self.params,
            "provenance": self.provenance,
            "arrays": {k: v.tolist() for k, v in self.arrays.items()},
        }


def pi_tr_params(estimator: TransferredPolicy) -> dict[str, Any]:
    """The parameters of a (fitted or unfitted) pi_tr estimator that its file keeps."""
    return {k: getattr(estimator, k) for k in PI_TR_PARAMS}


def from_pi_tr(
    estimator: TransferredPolicy,
    states: np.ndarray,
    actions: np.ndarray,
    task: Mapping,
    provenance: Mapping | None = None,
    allow_modules: Sequence[str] = (),
) -> PolicyFile:
    """The file of pi_tr: the estimator's parameters and its pairs (m, d), (m,)."""
    return PolicyFile(
        "pi_tr",
        "pi_tr",
        dict(task),
        pi_tr_params(estimator),
        {"states": states, "actions": actions},
        dict(provenance or {}),
        allow_modules=allow_modules,
    )


def from_psi(
    node: str,
    features: str,
    psi: np.ndarray,
    gamma: float,
    task: Mapping,
    provenance: Mapping | None = None,
    allow_modules: Sequence[str] = (),
) -> PolicyFile:
    """The file of the greedy policy of FVI node ``node``'s Psi (p,) on ``features``."""
    return PolicyFile(
        f"fvi:{node}",
        "greedy",
        dict(task),
        {"features": features, "gamma": gamma},
        {"psi": psi},
        dict(provenance or {}),
        allow_modules=allow_modules,
    )


# -- files --------------------------------------------------------------------------------
def save_policy(path: str | os.PathLike, policy_file: PolicyFile) -> None:
    """Write ``policy_file`` to ``path`` atomically (a temporary file in the same folder,
    synced, then renamed over ``path``): a reader sees the old file or the whole new one."""
    if not isinstance(policy_file, PolicyFile):
        raise ValueError(f"policy_file: expected a PolicyFile, got {type(policy_file).__name__}")
    text = _dumps(policy_file.to_json())
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, temp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(temp, path)
    except BaseException:
        if os.path.exists(temp):
            os.unlink(temp)
        raise
    try:  # the rename itself survives a crash once the folder is synced
        dir_fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


def load_policy(path: str | os.PathLike, allow_modules: Sequence[str] = ()) -> PolicyFile:
    """Read and validate a policy file: ValueError "policy file F: <field>: <problem>".

    Every field is checked: format, version, name, kind, the task description (as a node
    checks one that arrives on a topic), params, the arrays' shapes, finiteness and
    magnitude, actions in the task's action set, Psi's length for its feature set.
    ``allow_modules``: ``package.module:Class`` task kinds the caller's own configuration
    names (any other such kind is refused, nothing is imported).
    """
    where = f"policy file {os.fspath(path)}"
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as exc:
        raise ValueError(f"{where}: cannot read it: {exc.strerror or exc}") from None
    try:
        data = json.loads(raw.decode("utf-8"), parse_constant=_no_constant)
    except UnicodeDecodeError:
        raise ValueError(f"{where}: not a policy file (not UTF-8 text)") from None
    except json.JSONDecodeError as exc:
        cut = " (the file ends early: truncated?)" if exc.pos >= len(raw.rstrip()) else ""
        raise ValueError(
            f"{where}: not valid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}{cut}"
        ) from None
    except RecursionError:
        raise ValueError(f"{where}: not a policy file (nested too deeply)") from None
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise ValueError(
            f"{where}: not a cst_ros policy file (format {shown(got)}, not {FORMAT!r})"
        )
    version = data.get("version")
    if version != VERSION or isinstance(version, bool):
        raise ValueError(
            f"{where}: version {shown(version)} is not supported: this cst_ros reads version "
            f"{VERSION}"
        )
    keys = _keys_problem(data, _FIELDS, "fields")
    if keys:
        raise ValueError(f"{where}: {keys}")
    try:
        return PolicyFile(
            data["name"],
            data["kind"],
            data["task"],
            data["params"],
            data["arrays"],
            data["provenance"],
            path=os.fspath(path),
            allow_modules=allow_modules,
        )
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


# -- against a system ---------------------------------------------------------------------
def task_differences(policy_file: PolicyFile, system: System) -> list[str]:
    """How ``system``'s task differs from the file's: ``key: file value != system value``
    for each key of the task (the run's labels and the process noise aside)."""
    mine = _task_of(policy_file.task)
    theirs = _task_of(json.loads(json.dumps(system.describe())))
    out = []
    first = [k for k in ("kind", "state_names", "actions", "dt") if k in mine or k in theirs]
    for key in first + sorted((mine.keys() | theirs.keys()) - set(first)):
        a, b = mine.get(key, "(absent)"), theirs.get(key, "(absent)")
        if key == "params" and isinstance(a, dict) and isinstance(b, dict):
            out += [
                f"params.{k}: {shown(a.get(k, '(absent)'))} != {shown(b.get(k, '(absent)'))}"
                for k in sorted(a.keys() | b.keys())
                if a.get(k, "(absent)") != b.get(k, "(absent)")
            ]
        elif a != b:
            out.append(f"{key}: {shown(a)} != {shown(b)}")
    return out


def check_task(policy_file: PolicyFile, system: System) -> None:
    """Raise one ValueError if ``system`` is not the task the file was made for: "policy
    file F was made for task <kind> (<state names>; actions [...]), not for <kind> (...):
    <the first differences>"."""
    diffs = task_differences(policy_file, system)
    if not diffs:
        return
    where = f"policy file {policy_file.path}" if policy_file.path else "the policy file"
    shown_diffs = "; ".join(diffs[:3]) + (f"; +{len(diffs) - 3} more" if len(diffs) > 3 else "")
    raise ValueError(
        f"{where} ({policy_file.name}) was made for task {policy_file.describe_task()}, not "
        f"for {_task_phrase(system.describe())}: {shown_diffs}"
    )


def build_policy(policy_file: PolicyFile, system: System) -> Policy:
    """The policy of the file on ``system``, checked to be its task (``check_task``): the
    objects the controller builds from the graph's messages, acting bit for bit as they do.
    """
    check_task(policy_file, system)
    a, p = policy_file.arrays, policy_file.params
    if policy_file.kind == "pi_tr":
        return TransferredPolicy(**p).fit_pairs(
            a["states"], a["actions"], system.actions, system.space()
        )
    return GreedyPolicy(system, Features.for_system(p["features"], system), a["psi"], p["gamma"])


# -- checks -------------------------------------------------------------------------------
def _check_params(kind, params):
    if not isinstance(params, dict):
        raise ValueError(f"params must be a JSON object, got {shown(params)}")
    want = PI_TR_PARAMS if kind == "pi_tr" else ("features", "gamma")
    keys = _keys_problem(params, want)
    if keys:
        raise ValueError(f"params of a {kind} policy: {keys} (expected {list(want)})")
    if kind == "greedy":
        if not isinstance(params["features"], str) or not is_feature_set(params["features"]):
            raise ValueError(f"params.features: not a feature set: {shown(params['features'])}")
        gamma = params["gamma"]
        if not is_json_number(gamma) or not 0.0 <= gamma < 1.0:
            raise ValueError(f"params.gamma must be a number in [0, 1), got {shown(gamma)}")
        return {"features": params["features"], "gamma": float(gamma)}
    for k in ("beta2", "ridge"):
        if not is_json_number(params[k]):
            raise ValueError(f"params.{k} must be a finite number, got {shown(params[k])}")
    n = params["n_neighbors"]
    if isinstance(n, bool) or not isinstance(n, int):
        raise ValueError(f"params.n_neighbors must be an integer, got {shown(n)}")
    h = params["bandwidth"]
    if h is not None and not is_json_number(h):
        raise ValueError(f"params.bandwidth must be a finite number or null, got {shown(h)}")
    try:
        TransferredPolicy(**params)  # its own range checks
    except ValueError as exc:
        raise ValueError(f"params.{exc}") from None
    return dict(params)


def _check_arrays(kind, arrays, pf):
    if not isinstance(arrays, dict):
        raise ValueError(f"arrays must be a JSON object, got {shown(arrays)}")
    want = ARRAYS[kind]
    if set(arrays) != set(want):
        raise ValueError(f"arrays of a {kind} policy must be {list(want)}, got {list(arrays)}")
    out = {name: _array(f"arrays.{name}", arrays[name], ndim) for name, ndim in want.items()}
    task = pf.task
    if kind == "greedy":
        p = Features(pf.params["features"], task["state_names"], task["angle_names"]).n_features
        if out["psi"].shape != (p,):
            raise ValueError(
                f"arrays.psi: expected {p} weights (features {pf.params['features']!r} on "
                f"{len(task['state_names'])} state variables), got {out['psi'].shape[0]}"
            )
        return out
    S, a, d = out["states"], out["actions"], len(task["state_names"])
    if S.shape[0] == 0 or S.shape[1] != d:
        raise ValueError(f"arrays.states: expected shape (m >= 1, {d}), got {S.shape}")
    if a.shape != (S.shape[0],):
        raise ValueError(f"arrays.actions: expected {S.shape[0]} values, got {a.shape[0]}")
    bad = ~np.isin(a, np.asarray(task["actions"], dtype=np.float64))
    if bad.any():
        raise ValueError(
            f"arrays.actions: {int(bad.sum())} value(s) not in the task's action set "
            f"{task['actions']} (first: {a[bad][0]!r} at row {int(np.flatnonzero(bad)[0])})"
        )
    return out


def _keys_problem(data, want, what=""):
    """'missing [...], unknown [...]' of an object's keys against ``want``, or ''."""
    missing = [k for k in want if k not in data]
    unknown = [k for k in data if k not in want]
    what = f" {what}" if what else ""
    parts = [f"missing{what} {missing}"] if missing else []
    parts += [f"unknown{what} {unknown}"] if unknown else []
    return ", ".join(parts)


def _array(name, value, ndim):
    """A JSON array (nested lists) or ndarray as float64 of ``ndim`` dimensions, finite,
    |x| <= MAX_ABS; a bool, a string or a ragged row is refused."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiu":
            raise ValueError(f"{name}: expected numbers, got an array of {value.dtype}")
        arr = np.array(value, dtype=np.float64)
    else:
        obj = np.asarray(value, dtype=object) if isinstance(value, list) else None
        if obj is None or obj.ndim != ndim:
            got = f"{obj.ndim}-D (ragged?)" if obj is not None else shown(value)
            raise ValueError(f"{name}: expected a {ndim}-D array of numbers, got {got}")
        if not {type(v) for v in obj.flat} <= {int, float}:
            raise ValueError(f"{name}: every entry must be a number (not a bool or a string)")
        try:
            arr = obj.astype(np.float64)
        except OverflowError:
            raise ValueError(f"{name}: exceeds the magnitude bound |x| <= {MAX_ABS:g}") from None
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected {ndim} dimension(s), got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN/inf")
    if arr.size and np.abs(arr).max() > MAX_ABS:
        raise ValueError(f"{name}: exceeds the magnitude bound |x| <= {MAX_ABS:g}")
    arr.setflags(write=False)  # the file's values: a caller cannot change them in place
    return arr


def _check_json(name, value):
    """A JSON value: numbers finite, keys strings."""
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"{name}: keys must be strings, got {k!r}")
            _check_json(f"{name}.{k}", v)
    elif isinstance(value, list):
        for i, v in enumerate(value):
            _check_json(f"{name}[{i}]", v)
    elif isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"{name}: {value!r} is not a JSON number")
    elif value is not None and not isinstance(value, (str, int, float, bool)):
        raise ValueError(f"{name}: {type(value).__name__} is not a JSON value")


def _no_constant(name):
    raise ValueError(f"{name} is not a JSON number (only finite values are written)")


def _canonical(value):
    return json.loads(json.dumps(value, sort_keys=True))


def _same_bits(a, b):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def _task_of(description):
    task = {k: v for k, v in _canonical(dict(description)).items() if k not in RUN_KEYS}
    if isinstance(task.get("params"), dict):
        task["params"].pop("process_noise", None)
    return task


def _task_phrase(d):
    names = ", ".join(d.get("state_names", ()))
    actions = [float(a) for a in d.get("actions", ())]
    return f"{d.get('kind')} ({names}; actions {actions})"


def _dumps(obj):
    """JSON text: objects indented, a list of numbers or strings on one line, a table one
    row per line (readable and diffable); floats by repr, so they read back exactly."""
    return _pretty(obj, "") + "\n"


def _pretty(value, indent):
    inner = indent + " "
    if isinstance(value, dict) and value:
        items = [f"{inner}{json.dumps(k)}: {_pretty(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    if isinstance(value, list) and any(isinstance(v, (dict, list)) for v in value):
        return "[\n" + ",\n".join(inner + _pretty(v, inner) for v in value) + f"\n{indent}]"
    return json.dumps(value, allow_nan=False)
