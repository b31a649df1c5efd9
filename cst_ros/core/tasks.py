"""What a ``system.kind`` names, and the check that it meets the task contract.

A kind is one of

- a built-in name (``single_mass``, ``double_mass``, ``inverted_pendulum``, ``cartpole``);
- ``gymnasium:<env id>``, a gymnasium environment with a table entry
  (``cst_ros.core.gym_tasks``: the classic-control five);
- a name registered under the entry-point group ``cst_ros.systems`` by an installed
  package (``[project.entry-points."cst_ros.systems"] my_task = "pkg.mod:Class"``);
- ``package.module:Class``, a ``System`` subclass, imported only where the caller allows
  it (``allow_modules``): a configuration the user wrote does, a task description that
  arrived on a topic does not, unless the node's own parameters name that very kind.

Every kind is checked against the contract once, when it is first resolved
(``check_task_class``): one ``ValueError`` that names every part that is missing or wrong.
The contract is ``cst_ros.core.systems.System``; docs/tasks.md explains it with an example.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import os
import re
import sys
from collections.abc import Collection, Mapping
from importlib import metadata
from typing import Any

import numpy as np

from . import gym_tasks
from .systems import SCORE_METRICS, SYSTEMS, System

ENTRY_POINT_GROUP = "cst_ros.systems"
_MODULE_KIND = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")
_SCALARS = (bool, int, float, str)
_checked: dict[str, type] = {}  # kind -> its class, once it passed the contract check


def entry_point_kinds() -> dict[str, str]:
    """The installed ``cst_ros.systems`` entry points: {name: "module:attribute"}."""
    return {ep.name: ep.value for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def is_module_kind(kind: str) -> bool:
    """Whether ``kind`` has the form ``package.module:Class``."""
    return isinstance(kind, str) and bool(_MODULE_KIND.match(kind))


def known_kinds() -> list[str]:
    """The kinds any caller may name: built-ins, gymnasium envs, entry points."""
    return list(SYSTEMS) + gym_tasks.kinds() + sorted(entry_point_kinds())


def kind_allowed(kind: object, allow: Collection[str] = ()) -> str | None:
    """Why ``kind`` may not be resolved here, or None if it may (nothing is imported).

    ``allow``: ``package.module:Class`` kinds the caller's own configuration names.
    """
    if not isinstance(kind, str) or not kind:
        return f"expected a non-empty string, got {kind!r}"
    if kind in SYSTEMS or kind in entry_point_kinds():
        return None
    if kind.startswith(gym_tasks.PREFIX):
        return gym_tasks.check_kind(kind)
    if is_module_kind(kind):
        if kind in allow:
            return None
        return (
            f"{kind!r} names a module to import, which only this process's own parameters "
            f"may do (it is not a built-in, gymnasium or installed entry-point kind)"
        )
    return (
        f"unknown system kind {kind!r}; expected one of {known_kinds()}, "
        f"'gymnasium:<env id>' or 'package.module:Class'"
    )


def system_class(kind: str, allow_modules: bool | Collection[str] = True) -> type[System]:
    """The ``System`` subclass a kind names, checked against the contract.

    ``allow_modules``: True to import any ``package.module:Class`` (the caller's own
    configuration), or the collection of such kinds that may be imported (a node: the
    kinds its own parameters name).  Raises ValueError naming what is wrong.
    """
    allow = (kind,) if allow_modules is True else tuple(allow_modules or ())
    problem = kind_allowed(kind, allow)  # before the cache: what may be named is per caller
    if problem:
        raise ValueError(problem)
    if kind in _checked:
        return _checked[kind]
    if kind in SYSTEMS:
        # ours: test_tasks checks each against the contract; checked here too, every node
        # and launch would step one at start-up (and load scipy.linalg for a linear one)
        _checked[kind] = SYSTEMS[kind]
        return SYSTEMS[kind]
    cls = unchecked_class(kind, allow)
    check_task_class(cls, kind)
    _checked[kind] = cls
    return cls


def unchecked_class(kind: str, allow_modules: bool | Collection[str] = True) -> object:
    """What a kind names, imported (where allowed, as ``system_class``) but not checked
    against the contract: ``cst-ros task check`` reports each part of the check itself."""
    allow = (kind,) if allow_modules is True else tuple(allow_modules or ())
    problem = kind_allowed(kind, allow)
    if problem:
        raise ValueError(problem)
    if kind in SYSTEMS:
        return SYSTEMS[kind]
    if kind.startswith(gym_tasks.PREFIX):
        return gym_tasks.system_class(kind)
    return _load(kind, entry_point_kinds().get(kind, kind))


def import_from_folder(kind: str, folder: str | os.PathLike) -> bool:
    """Let a ``package.module:Class`` kind be imported from ``folder``, the folder of the
    experiment file that names it, where its top-level package is not importable
    otherwise but lies in that folder (``<folder>/<package>.py`` or a package there):
    the folder goes first on ``sys.path`` and on ``PYTHONPATH`` (so the grid's workers and
    the launch's nodes import it the same way).  True if the folder was added.

    What ``cst-ros task new`` relies on: its experiment file names the task module next to
    it, and runs from any directory without an install or a PYTHONPATH of the user's."""
    if not is_module_kind(kind):
        return False
    top = kind.partition(":")[0].split(".")[0]
    folder = os.path.abspath(folder)
    here = os.path.isfile(os.path.join(folder, f"{top}.py")) or os.path.isfile(
        os.path.join(folder, top, "__init__.py")
    )
    if not here or folder in sys.path:
        return False
    try:
        spec = importlib.util.find_spec(top)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin is not None:  # importable already: that one wins
        return False
    sys.path.insert(0, folder)
    importlib.invalidate_caches()
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = folder + (os.pathsep + old if old else "")
    return True


def _load(kind: str, target: str) -> Any:
    module_name, _, attr = target.partition(":")
    where = f"system kind {kind!r}" + (f" (entry point {target!r})" if target != kind else "")
    try:
        obj = importlib.import_module(module_name)
    except Exception as exc:  # noqa: BLE001 - any failure inside the plugin is one line
        raise ValueError(
            f"{where}: importing {module_name} failed: {type(exc).__name__}: {exc}"
        ) from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"{where}: module {module_name} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def make_system(kind: str, allow_modules: bool | Collection[str] = True, **params: Any) -> System:
    """Build a system by its ``kind`` with keyword parameters (from a config or a task
    description's ``params``); ``allow_modules`` as in ``system_class``."""
    cls = system_class(kind, allow_modules)
    try:
        system = cls(**params)
    except TypeError as exc:
        raise ValueError(f"parameters of {kind}: {exc}") from exc
    if system.kind != kind:  # a plugin is known by the name it was built by (descriptions)
        system.kind = kind
    return system


def system_defaults(kind: str, allow_modules: bool | Collection[str] = True) -> dict[str, Any]:
    """The constructor parameters of a kind and their defaults (a gymnasium kind's
    ``env_kwargs`` as a nested dict): what ``<role>.system.*`` may set."""
    return dict(system_class(kind, allow_modules).parameter_defaults())


def is_parameter_value(value: object) -> bool:
    """Whether ``value`` has a ROS parameter type: bool, int, float, str or a non-empty
    list/tuple of one of them, or (``env_kwargs``) a mapping of such values."""
    if isinstance(value, Mapping):
        return all(isinstance(k, str) and is_parameter_value(v) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return bool(value) and len({type(v) for v in value}) == 1 and type(value[0]) in _SCALARS
    return type(value) in _SCALARS


def check_task_class(cls: object, kind: str = "") -> None:
    """Raise one ValueError naming every way ``cls`` breaks the task contract.

    Checked: a ``System`` subclass; state names; a dynamics hook and a reward; every
    constructor parameter with a default of a ROS parameter type; that the defaults build
    an instance whose units, angles, JointState view (every state variable reported or
    declared unobserved), box and actions fit the state names, whose
    ``params()`` rebuild it, and whose step, reward and terminal test give the right
    shapes on two states of its box.
    """
    label = f"system kind {kind!r}" if kind else repr(cls)
    if not (inspect.isclass(cls) and issubclass(cls, System)):
        raise ValueError(f"{label}: {contract_problems(cls)[0]}")
    problems = contract_problems(cls)
    if problems:
        raise ValueError(
            f"{label} ({cls.__module__}.{cls.__qualname__}) does not meet the task contract "
            f"(docs/tasks.md): " + "; ".join(problems)
        )


def contract_problems(cls: object) -> list[str]:
    """Every way ``cls`` breaks the task contract, one ``"<part>: <problem>"`` each, the
    class-level parts first (the instance's only if those pass); [] if it meets it."""
    if not (inspect.isclass(cls) and issubclass(cls, System)):
        what = f"the class {cls.__name__}" if inspect.isclass(cls) else type(cls).__name__
        return [f"is {what}, not a subclass of cst_ros.core.systems.System (docs/tasks.md)"]
    return _class_problems(cls) or _instance_problems(cls)


def _class_problems(cls):
    out = []
    names = cls.state_names
    if (
        not isinstance(names, (tuple, list))
        or not names
        or not all(isinstance(n, str) and n for n in names)
        or len(set(names)) != len(names)
    ):
        out.append(f"state_names: expected distinct non-empty strings, got {names!r}")
    if cls.derivatives is System.derivatives and cls.dynamics is System.dynamics:
        out.append("dynamics: implements neither derivatives(x, u) nor dynamics(states, actions)")
    if cls.reward is System.reward and cls.transition_reward is System.transition_reward:
        out.append(
            "reward: implements neither reward(states) nor "
            "transition_reward(states, actions, next_states)"
        )
    for name in ("derivatives", "dynamics", "reward", "transition_reward", "terminal"):
        if not callable(getattr(cls, name, None)):
            out.append(f"{name}: is not callable")
    if cls.score_metric not in SCORE_METRICS:
        out.append(f"score_metric: expected one of {SCORE_METRICS}, got {cls.score_metric!r}")
    try:
        defaults = cls.parameter_defaults()
    except (TypeError, ValueError) as exc:
        return out + [f"constructor: {exc}"]
    for name, default in defaults.items():
        if default is inspect.Parameter.empty:
            out.append(f"constructor parameter {name!r} has no default")
        elif not is_parameter_value(default):
            out.append(
                f"constructor parameter {name!r}: default {default!r} is not a ROS parameter "
                f"type (bool, int, float, str or a non-empty list of one)"
            )
    return out


def _instance_problems(cls):
    try:
        system = cls()
    except Exception as exc:  # noqa: BLE001 - the plugin's own error, reported as a problem
        return [f"the defaults do not build it: {type(exc).__name__}: {exc}"]
    out = []
    d = len(system.state_names)
    for attr in ("state_units",):
        v = getattr(system, attr)
        if v and (len(v) != d or not all(isinstance(u, str) for u in v)):
            out.append(f"{attr}: expected {d} strings (one per state variable), got {v!r}")
    bad = [a for a in system.angle_names if a not in system.state_names]
    if bad:
        out.append(f"angle_names: {bad} are not state variables {list(system.state_names)}")
    out += joint_view_problems(system)
    steps = system.max_episode_steps
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        out.append(f"max_episode_steps: expected None or an integer >= 1, got {steps!r}")
    try:
        system.params()
    except AttributeError as exc:
        out.append(
            f"params(): {exc} (the constructor must store every argument under its own name)"
        )
    if out:
        return out
    try:
        s = system.sample_states(np.random.default_rng(0), 2)
        a = system.actions[:2] if system.n_actions > 1 else np.repeat(system.actions, 2)
        nxt = system.step(s, a)
        if np.shape(nxt) != (2, d) or not np.all(np.isfinite(nxt)):
            out.append(f"step: expected finite successors of shape (2, {d}), got {np.shape(nxt)}")
        else:
            r = np.asarray(system.transition_reward(s, a, nxt))
            if r.shape != (2,) or not np.all(np.isfinite(r)):
                out.append(f"reward: expected 2 finite rewards for 2 states, got {r!r}")
            t = np.asarray(system.terminal(nxt))
            if t.shape != (2,) or t.dtype != bool:
                out.append(f"terminal: expected a (2,) bool array for 2 states, got {t!r}")
    except Exception as exc:  # noqa: BLE001 - the plugin's own error, reported as a problem
        out.append(f"a step from its box failed: {type(exc).__name__}: {exc}")
    if not out and any(how == "derived" for _, how in system.unobserved):
        out += _derived_problems(system)
    return out


def joint_view_problems(system: System) -> list[str]:
    """Every way the JointState view of ``system`` breaks the contract (docs/tasks.md): a
    joint that is no (name, position variable, velocity variable) triple of its state, an
    ``unobserved`` entry that is no (variable, float or "derived") pair, a state variable
    that the view leaves uncovered and undeclared or covers twice, and an actuated joint
    that is not one of the joints.  [] when the view is sound."""
    names = list(system.state_names)
    out, covered = [], []
    joints = system.joints if isinstance(system.joints, (tuple, list)) else [system.joints]
    for joint in joints:
        if (
            not isinstance(joint, (tuple, list))
            or len(joint) != 3
            or not (isinstance(joint[0], str) and joint[0])
            or any(v not in names for v in joint[1:])
        ):
            out.append(
                f"joints: {joint!r} must be (joint name, position variable, velocity "
                f"variable) of {names}"
            )
        else:
            covered += joint[1:]
    if len({j[0] for j in joints if isinstance(j, (tuple, list)) and j}) != len(joints):
        out.append(f"joints: joint names must be distinct, got {list(joints)!r}")
    unobserved = system.unobserved
    for entry in unobserved if isinstance(unobserved, (tuple, list)) else [unobserved]:
        how = entry[1] if isinstance(entry, (tuple, list)) and len(entry) == 2 else None
        if how is None or entry[0] not in names or not _is_how(how):
            out.append(
                f"unobserved: {entry!r} must be (state variable, a constant value or "
                f"'derived'), the variable one of {names}"
            )
        else:
            covered.append(entry[0])
    uncovered = [n for n in names if n not in covered]
    if uncovered:
        out.append(
            f"joints: the JointState view leaves {', '.join(map(repr, uncovered))} uncovered "
            f"and undeclared: report it in a joint, or declare it in unobserved with how it "
            f"is obtained"
        )
    twice = sorted({n for n in covered if covered.count(n) > 1})
    if twice:
        out.append(f"joints: {', '.join(map(repr, twice))} covered more than once")
    if system.actuated_joint not in [j[0] for j in joints if isinstance(j, (tuple, list))]:
        out.append(f"actuated_joint: {system.actuated_joint!r} is not one of the joints")
    return out


def _is_how(how: object) -> bool:
    if how == "derived":
        return True
    return type(how) in (int, float) and np.isfinite(how)


def _derived_problems(system: System) -> list[str]:
    # derive_unobserved on two states of the box, the derived variables blanked out: it
    # must fill exactly those, finite, and keep the reported ones
    s = system.sample_states(np.random.default_rng(0), 2)
    derived = [system.state_names.index(n) for n, how in system.unobserved if how == "derived"]
    blank = s.copy()
    blank[:, derived] = np.nan
    try:
        got = np.asarray(system.derive_unobserved(blank.copy(), system.actions[:1].repeat(2)))
    except Exception as exc:  # noqa: BLE001 - the plugin's own error, reported as a problem
        return [f"derive_unobserved: failed: {type(exc).__name__}: {exc}"]
    keep = np.setdiff1d(np.arange(s.shape[1]), derived)
    if got.shape != s.shape or not np.all(np.isfinite(got)):
        return [f"derive_unobserved: expected finite states of shape {s.shape}, got {got!r}"]
    if not np.array_equal(got[:, keep], s[:, keep]):
        return ["derive_unobserved: changed a reported variable (it fills only the derived)"]
    return []
