"""Experiment configuration: typed dataclasses, and the ROS 2 parameter files that override them.

``ExperimentConfig`` and its sections (``SourceTaskConfig``, ``TargetTaskConfig``,
``MappingConfig``, ``TransferConfig``, ``FVIConfig``, ``EvaluationConfig``) are the one home
of every parameter's default, unit, range, choices and description (dataclass field
metadata, see ``setting``).  Constructing one validates it (``__post_init__``); the nodes
declare their ROS parameters from the same fields (``cst_ros.ros.params``), so
``ros2 param describe`` shows what the dataclasses say.

The files in ``config/`` only override: ``/**:`` (or a node name) -> ``ros__parameters:``
-> nested keys.  Nested keys are what ROS turns into dotted parameter names
(``mapping.beta1``); ``ExperimentConfig.from_yaml`` reads a file, ``to_parameters`` gives
the flat ROS view and ``from_parameters`` reads it back.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import yaml

from ._validation import MAX_ROWS
from .features import FEATURE_SETS, is_feature_set

EXPERIMENTS = ("mass_spring", "pendulum_cartpole")


def config_dir() -> str:
    """The installed ``share/cst_ros/config`` or, from a source checkout, ``config/``."""
    candidates = [
        os.path.join(sys.prefix, "share", "cst_ros", "config"),
        os.path.join(os.path.dirname(__file__), "..", "..", "config"),
    ]
    try:  # a colcon/ROS install: the ament index knows the share directory
        from ament_index_python.packages import get_package_share_directory

        candidates.insert(0, os.path.join(get_package_share_directory("cst_ros"), "config"))
    except (ImportError, LookupError, ValueError, OSError):
        pass  # no ament index (or $AMENT_PREFIX_PATH), or cst_ros not in it: the others
    for c in candidates:
        if os.path.isfile(os.path.join(c, "mass_spring.yaml")):
            return os.path.abspath(c)
    raise FileNotFoundError(f"cst_ros config directory not found; looked in {candidates}")


def experiment_names() -> list[str]:
    """The experiments shipped under ``config/`` (the paper's and the others), by name."""
    try:
        folder = config_dir()
    except FileNotFoundError:
        return list(EXPERIMENTS)
    return sorted(f[: -len(".yaml")] for f in os.listdir(folder) if f.endswith(".yaml"))


def config_path(name_or_path: str) -> str:
    """Path of an experiment's file: an existing path, or the name of a file under
    ``config/`` (``mass_spring`` is ``config/mass_spring.yaml``)."""
    if os.path.isfile(name_or_path):
        return name_or_path
    names = experiment_names()
    if name_or_path in names:
        return os.path.join(config_dir(), f"{name_or_path}.yaml")
    raise ValueError(
        f"experiment: {name_or_path!r} is neither a file nor one of {', '.join(names)}"
    )


def load_parameters(name_or_path: str, node_name: str | None = None) -> dict:
    """The nested ``ros__parameters`` of a parameter file (for ``node_name``, if given,
    merged as rcl does; otherwise every entry, which must not contradict each other)."""
    path = config_path(name_or_path)
    params = unflatten(load_param_file(path, node_name))
    if not params:
        raise ValueError(
            f"{path}: no ros__parameters" + (f" for {node_name!r}" if node_name else "")
        )
    for role in ("source", "target"):  # a task module beside the file: importable from it
        system = params.get(role, {}).get("system") if isinstance(params.get(role), dict) else 0
        kind = system.get("kind") if isinstance(system, dict) else None
        if isinstance(kind, str) and ":" in kind and not kind.startswith("gymnasium:"):
            from .tasks import import_from_folder  # only here: tasks loads the systems

            import_from_folder(kind, os.path.dirname(os.path.abspath(path)))
    return params


def flatten(params: Mapping, prefix: str = "") -> dict:
    """Nested dict -> {'a.b.c': value}, the ROS parameter names."""
    out = {}
    for k, v in params.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, name + "."))
        else:
            out[name] = v
    return out


def unflatten(flat: Mapping) -> dict:
    """{'a.b.c': value} -> nested dict (inverse of ``flatten``)."""
    out = {}
    for name, v in flat.items():
        node = out
        *head, last = name.split(".")
        for h in head:
            node = node.setdefault(h, {})
        node[last] = v
    return out


class _RosYamlLoader(yaml.SafeLoader):
    """SafeLoader that, like rcl's parser, reads ``1e-3`` as a float.

    PyYAML follows YAML 1.1, where a float needs a dot (``1.0e-3``) and
    ``1e-3`` is a string; rcl converts it to a double.
    """


_RosYamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                   |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                   |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                   |[-+]?\.(?:inf|Inf|INF)
                   |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def node_pattern(key: str) -> re.Pattern:
    """A node name pattern of a params file's key or a ``-p node:`` prefix, as rcl
    matches it against a fully qualified node name."""
    # rcl's wildcards: '**' matches any number of name tokens, '*' exactly one.
    tokens = [t for t in key.strip("/").split("/") if t]
    parts = []
    for token in tokens:
        if token == "**":
            parts.append(r"(/[^/]+)*")
        elif token == "*":
            parts.append(r"/[^/]+")
        else:
            parts.append("/" + re.escape(token))
    return re.compile("".join(parts) + r"\Z")


def _node_entries(tree: dict, prefix: str, where: str, out: list) -> None:
    for key, value in tree.items():
        if not isinstance(value, dict):
            raise ValueError(
                f"{where}: '{prefix}/{key}' should map to 'ros__parameters:' "
                f"or to nested node names, got {value!r}"
            )
        name = f"{prefix}/{str(key).strip('/')}"
        if "ros__parameters" in value:
            params = value["ros__parameters"]
            if not isinstance(params, dict):
                raise ValueError(
                    f"{where}: '{name}/ros__parameters' should be a mapping, got {params!r}"
                )
            out.append((name, flatten(params)))
            rest = {k: v for k, v in value.items() if k != "ros__parameters"}
            if rest:
                raise ValueError(
                    f"{where}: unexpected keys {sorted(rest)} next to '{name}/ros__parameters'"
                )
        else:
            _node_entries(value, name, where, out)


def load_param_file(path: str | Path, node: str | None = None) -> dict[str, Any]:
    """Read a ROS ``ros__parameters`` YAML file into a flat ``{name: value}`` dict.

    Nested mappings below ``ros__parameters`` become dotted names, as in ROS
    (``model: {gamma: 0.9}`` -> ``'model.gamma'``).

    Parameters
    ----------
    path : str or Path
    node : str, optional
        Fully qualified node name (``'/target/mapper'``; a plain ``'mapper'``
        means the root namespace). Entries whose key matches it (``/**``,
        ``/*/mapper``, ``/**/mapper``, ``target: {mapper: ...}``, ...) are
        merged in file order, later ones winning, as rcl does. Without it
        all entries are merged, and a name given two different values is an
        error.

    Raises
    ------
    ValueError
        File structure not in the ROS format (message says where).
    """
    where = str(path)
    with open(path, encoding="utf-8") as f:
        try:
            tree = yaml.load(f, Loader=_RosYamlLoader)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            at = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
            what = getattr(exc, "problem", None) or str(exc).splitlines()[0]
            raise ValueError(f"{where}: not valid YAML: {what}{at}") from None
    if tree is None:
        return {}
    if not isinstance(tree, dict):
        raise ValueError(f"{where}: expected a mapping of node names to 'ros__parameters:'")
    entries: list = []
    _node_entries(tree, "", where, entries)
    result: dict[str, Any] = {}
    if node is not None:
        fqn = node if node.startswith("/") else "/" + node
        for key, flat in entries:
            if node_pattern(key).match(fqn):
                result.update(flat)
        return result
    origin: dict[str, str] = {}
    for key, flat in entries:
        for name, value in flat.items():
            if name in result and result[name] != value:
                raise ValueError(
                    f"{where}: '{name}' is {result[name]!r} for '{origin[name]}' "
                    f"but {value!r} for '{key}'; pass node= to choose"
                )
            result[name] = value
            origin[name] = key
    return result


# -- the typed configuration -------------------------------------------------------------
# Algorithm 4's options (cst_ros.core.fitted_value_iteration and core.experiment use them):
SAMPLE_HANDLING = ("replace", "accumulate")
# fvi.stop: the Psi test only; with the policy test on changed greedy actions; with it or a
# stable monitor reward (see FittedValueIterationTransfer)
STOP_TESTS = ("psi", "policy", "policy_or_reward")
POSITIVE = (1e-12, 1e12)  # the range of a strictly positive float parameter
# The sample limit, one for every command and node (a count of states the graph sends in
# one request): a message holds at most MAX_ROWS rows, and each target sample takes at
# least two of them (chi's training set holds it and its successor; Algorithm 1's model
# request its successors under each of the |A2| >= 2 actions).  Per task the limit is
# lower where |A| > 2 (``sample_limit``), and lower still where the memory is
# (``samples_problem``).
MAX_SAMPLES = MAX_ROWS // 2
SAMPLE_RANGE = (1, MAX_SAMPLES)
SAMPLE_LIMIT_WHY = (
    f"the sample limit: one message of the node graph holds at most {MAX_ROWS} rows and "
    f"each sample takes at least 2 (msg_docs/README.md, Limits)"
)
_SCALARS = (bool, int, float, str)


def value_kind(name: str, default: Any) -> type:
    """The element type of a parameter: bool, int, float or str (ROS parameters are
    statically typed; a list's elements share one type)."""
    value = default
    if isinstance(value, (list, tuple)):
        if not value:
            raise ValueError(f"parameter '{name}': an empty list default has no type")
        value = value[0]
    for t in _SCALARS:  # bool first: bool is a subclass of int
        if type(value) is t:
            return t
    raise ValueError(f"parameter '{name}': unsupported default {default!r}")


def setting(
    default: Any,
    description: str,
    *,
    unit: str = "",
    range: tuple[float, float] | None = None,
    choices: Sequence[str] | None = None,
    read_only: bool = True,
    why: str = "",
) -> Any:
    """A dataclass field that is a parameter: its default and what ROS shows of it.

    Parameters
    ----------
    default : bool, int, float, str or non-empty tuple of one of them
        Fixes the parameter type (a YAML ``1`` for a float parameter is an error, as in
        ROS: write ``1.0``).
    description : str
    unit : str, optional
        Shown after the description, e.g. ``"m/s"``.
    range : (low, high), optional
        Inclusive bounds of an int or float value (of each element of a list).
    choices : sequence of str, optional
        The allowed values of a string parameter.
    read_only : bool
        Settable only at start-up (command line, params file).  The experiment's
        parameters are all read-only: a run uses one value throughout, so a change would
        be accepted and silently ignored.
    why : str, optional
        Why the range is what it is, said when a value is out of it.
    """
    name = description or "?"
    kind = value_kind(name, default)
    if range is not None:
        if kind not in (int, float):
            raise ValueError(
                f"parameter '{name}': range needs an int or float default, got {default!r}"
            )
        if not range[0] <= range[1]:
            raise ValueError(f"parameter '{name}': range {range} is empty")
    if choices is not None and kind is not str:
        raise ValueError(f"parameter '{name}': choices need a str default, got {default!r}")
    meta = {
        "description": description,
        "unit": unit,
        "range": range,
        "choices": tuple(choices) if choices is not None else None,
        "read_only": read_only,
        "why": why,
    }
    problem = check_value(name, default, meta, default)
    if problem:
        raise ValueError(f"default: {problem}")
    return field(default=default, metadata=meta)


def section(cls: type) -> Any:
    """A dataclass field holding a nested section (its parameters get the field's name
    and a dot as prefix)."""
    return field(default_factory=cls, metadata={"section": cls})


def check_value(name: str, value: Any, meta: Mapping, default: Any) -> str | None:
    """Why ``value`` is not acceptable for the parameter ``name`` (with ``setting``
    metadata ``meta`` and type of ``default``), or None if it is."""
    kind = value_kind(name, default)
    is_list = isinstance(default, (list, tuple))
    if is_list != isinstance(value, (list, tuple)):
        return f"parameter '{name}': expected {'a list' if is_list else 'a scalar'}, got {value!r}"
    items = value if is_list else [value]
    low_high = meta.get("range")
    choices = meta.get("choices")
    for item in items:
        if type(item) is not kind:
            hint = (
                " (write it with a decimal point)" if kind is float and type(item) is int else ""
            )
            return f"parameter '{name}': expected {kind.__name__}, got {item!r}{hint}"
        if kind is float and not math.isfinite(item):
            return f"parameter '{name}': expected a finite value, got {item!r}"
        if low_high is not None and not low_high[0] <= item <= low_high[1]:
            why = f" ({meta['why']})" if meta.get("why") else ""
            return f"parameter '{name}': {item!r} out of range [{low_high[0]}, {low_high[1]}]{why}"
        if choices is not None and item not in choices:
            return f"parameter '{name}': {item!r} not one of {list(choices)}"
    return None


def parameter_fields(cls: type) -> list:
    """The fields of a config dataclass that are parameters (made by ``setting``)."""
    return [f for f in fields(cls) if "description" in f.metadata]


def describe(f: Any) -> str:
    """A field's description as ROS shows it: with its unit and choices."""
    text = f.metadata["description"]
    if f.metadata.get("unit"):
        text = f"{text} [{f.metadata['unit']}]"
    if f.metadata.get("choices") is not None:
        text = f"{text} (one of: {', '.join(f.metadata['choices'])})".lstrip()
    return text


@dataclass(frozen=True)
class Section:
    """Base of every config dataclass: validates its fields on construction.

    ``PREFIX`` is the section's place in the parameter names (``"mapping."``), so that a
    message names the parameter as it is written in a YAML file or on the command line.
    """

    PREFIX: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in parameter_fields(type(self)):
            value = getattr(self, f.name)
            if isinstance(value, list):  # lists from YAML / ROS arrays: stored as tuples
                value = tuple(v.item() if hasattr(v, "item") else v for v in value)
                object.__setattr__(self, f.name, value)
            problem = check_value(self.PREFIX + f.name, value, f.metadata, f.default)
            if problem:
                raise ValueError(problem)
        self.check()

    def check(self) -> None:
        """Cross-field checks of a section (none by default)."""

    def to_dict(self) -> dict:
        """The nested dict of this section (lists for tuples), as in a YAML file."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Section):
                v = v.to_dict()
            elif isinstance(v, tuple):
                v = list(v)
            elif isinstance(v, Mapping):
                v = {k: list(x) if isinstance(x, tuple) else x for k, x in v.items()}
            out[f.name] = v
        return out

    def to_parameters(self) -> dict:
        """The flat ``{dotted.name: value}`` view: ROS parameter names and values."""
        return flatten(self.to_dict())

    @classmethod
    def from_dict(cls, data: Mapping, where: str = "") -> Section:
        """Build from a nested dict (a YAML file's ``ros__parameters``): keys not given
        keep their defaults, an unknown key is an error."""
        if not isinstance(data, Mapping):
            raise ValueError(
                f"{where}parameter '{cls.PREFIX.rstrip('.')}': expected a mapping, got {data!r}"
            )
        known = {f.name: f for f in fields(cls)}
        unknown = [cls.PREFIX + k for k in data if k not in known]
        if unknown:
            raise ValueError(
                f"{where}unknown parameter(s) {unknown}"
                f"{did_you_mean(unknown, [cls.PREFIX + k for k in known])}; the known ones "
                f"of {cls.__name__}: {[cls.PREFIX + k for k in known]}"
            )
        kwargs = {}
        for name, value in data.items():
            sub = known[name].metadata.get("section")
            kwargs[name] = sub.from_dict(value, where) if sub is not None else value
        try:
            return cls(**kwargs)
        except ValueError as exc:
            raise ValueError(f"{where}{exc}") from None

    @classmethod
    def from_parameters(cls, flat: Mapping) -> Section:
        """Inverse of ``to_parameters`` (a subset of the names is enough)."""
        return cls.from_dict(unflatten(flat))

    def with_values(self, flat: Mapping) -> Section:
        """A copy with some ``{dotted.name: value}`` parameters changed (validated)."""
        current = self.to_parameters()
        unknown = [k for k in flat if k not in current]
        if unknown:
            raise ValueError(f"unknown parameter(s) {unknown}{did_you_mean(unknown, current)}")
        return type(self).from_parameters({**current, **flat})


def did_you_mean(unknown: Sequence[str], known: Iterable[str]) -> str:
    """'; did you mean ...?' naming the closest known name of each unknown one (a
    misspelt key), or '' where none is close."""
    known = list(known)
    hints = []
    for name in unknown:
        close = difflib.get_close_matches(name, known, n=1, cutoff=0.75)
        if close:
            hints.append(f"{close[0]!r} for {name!r}")
    return f"; did you mean {', '.join(hints)}?" if hints else ""


def system_defaults(kind: str) -> dict:
    """The constructor parameters of a system kind and their defaults (the systems'
    constructors are the one home of the systems' parameters; cst_ros.core.tasks says
    what a kind may name)."""
    # tasks imports the systems and so scipy, which the ROS 2 launch file (importing
    # this module through cst_ros.launch, in ros2cli's Python) does not have
    from .tasks import system_defaults as defaults

    return defaults(kind)


def system_field(kind: str) -> Any:
    """The ``system`` field of a task: ``{"kind": ..., constructor parameters}``."""
    return field(
        default_factory=lambda: {"kind": kind},
        metadata={"system": True},
    )


@dataclass(frozen=True)
class TaskConfig(Section):
    """One task of an experiment: its system, common subspace and feature set."""

    system: dict = system_field("single_mass")
    subspace: tuple[str, ...] = setting(("x1", "v1"), "common-subspace variables of this task")
    # not a choices field: besides FEATURE_SETS any grid name hat<k> / rbf<k> is valid
    features: str = setting(
        "quadratic",
        f"feature set of V = Psi^T Phi(s) (one of: {', '.join(FEATURE_SETS)}, "
        "or a grid hat<k> / rbf<k>, e.g. rbf5)",
    )

    def check(self) -> None:
        if not is_feature_set(self.features):
            raise ValueError(
                f"parameter '{self.PREFIX}features': {self.features!r} not one of "
                f"{list(FEATURE_SETS)} nor a grid name hat<k> / rbf<k> (e.g. rbf5)"
            )
        # the system's own parameters: names and types from its constructor, complete
        where = f"{self.PREFIX}system"
        if self.system is None:  # a node that learns the system from its task description
            return
        if not isinstance(self.system, Mapping) or "kind" not in self.system:
            raise ValueError(
                f"parameter '{where}': expected a mapping with 'kind', got {self.system!r}"
            )
        kind = self.system["kind"]
        try:
            defaults = system_defaults(kind)
        except ValueError as exc:
            raise ValueError(f"parameter '{where}.kind': {exc}") from None
        unknown = [k for k in self.system if k != "kind" and k not in defaults]
        if unknown:
            raise ValueError(
                f"parameter '{where}': {kind} has no parameter(s) {unknown}"
                f"{did_you_mean(unknown, defaults)}; its parameters: {sorted(defaults)}"
            )
        system = {"kind": kind}
        for name, default in defaults.items():
            system[name] = _system_value(
                f"{where}.{name}", self.system.get(name, default), default
            )
        object.__setattr__(self, "system", system)
        names = system_state_names(kind)
        bad = [v for v in self.subspace if v not in names]
        if bad or len(set(self.subspace)) != len(self.subspace):
            raise ValueError(
                f"parameter '{self.PREFIX}subspace': expected distinct names of "
                f"{kind}'s state variables {list(names)}, got {list(self.subspace)}"
            )


def _system_value(name: str, value: Any, default: Any) -> Any:
    """A system parameter's value checked against its default's type (lists as tuples);
    a mapping default (a gymnasium kind's ``env_kwargs``) is checked key by key."""
    if isinstance(default, Mapping):
        if not isinstance(value, Mapping):
            raise ValueError(f"parameter '{name}': expected a mapping, got {value!r}")
        unknown = sorted(set(value) - set(default))
        if unknown:
            raise ValueError(
                f"parameter '{name}': no parameter(s) {unknown}; its parameters: {sorted(default)}"
            )
        return {k: _system_value(f"{name}.{k}", value.get(k, d), d) for k, d in default.items()}
    if isinstance(value, list):
        value = tuple(v.item() if hasattr(v, "item") else v for v in value)
    problem = check_value(name, value, {}, default)
    if problem:
        raise ValueError(problem)
    return value


def system_state_names(kind: str) -> tuple:
    """The state variable names of a system kind."""
    from .tasks import system_class

    return tuple(system_class(kind).state_names)


@dataclass(frozen=True)
class SourceTaskConfig(TaskConfig):
    """The source task, and how its policy pi1* is learned (Algorithm 4, random prior)."""

    PREFIX: ClassVar[str] = "source."
    system: dict = system_field("single_mass")
    fvi_samples: int = setting(
        5000, "f of the source-task FVI", range=SAMPLE_RANGE, why=SAMPLE_LIMIT_WHY
    )
    sample_handling: str = setting(
        "replace", "pi1*'s Algorithm 4 sample handling", choices=SAMPLE_HANDLING
    )
    stop: str = setting("psi", "pi1*'s Algorithm 4 stop tests", choices=STOP_TESTS)
    # a discount is per control step: a source task with another dt (or a longer task, as
    # gymnasium's Pendulum-v1 is) may need its own
    gamma: float = setting(
        0.0, "discount of pi1*'s FVI (0: the experiment's gamma)", range=(0.0, 0.999999)
    )


@dataclass(frozen=True)
class TargetTaskConfig(TaskConfig):
    """The target task (its Algorithm 4 options are those of ``fvi``)."""

    PREFIX: ClassVar[str] = "target."
    system: dict = system_field("double_mass")


@dataclass(frozen=True)
class MappingConfig(Section):
    """Algorithm 2: the inter-state mapping chi."""

    PREFIX: ClassVar[str] = "mapping."
    beta1: float = setting(
        0.9, "Algorithm 2 pattern distance threshold", unit="subspace units", range=POSITIVE
    )
    scale_subspace: bool = setting(False, "divide patterns by their std before matching")
    use_successors: bool = setting(True, "train chi on matched successor pairs too")
    n_neighbors: int = setting(16, "LWR neighbours of chi", range=(1, 10_000))
    subspace: str = setting(
        "given",
        "common subspace: the tasks' own subspace lists (given) or found from the "
        "transitions by core/common_subspace.py (auto)",
        choices=("given", "auto"),
    )


@dataclass(frozen=True)
class TransferConfig(Section):
    """Algorithm 3: the transferred policy pi_tr."""

    PREFIX: ClassVar[str] = "transfer."
    beta2: float = setting(
        1.5, "Algorithm 3 successor distance threshold", unit="source units", range=POSITIVE
    )
    n_neighbors: int = setting(16, "LWR neighbours of pi_tr", range=(1, 10_000))


@dataclass(frozen=True)
class GuardConfig(Section):
    """The negative-transfer guard (core/transfer_guard.py): pi_tr against the random prior
    on the target model before Algorithm 4 is seeded from it."""

    PREFIX: ClassVar[str] = "guard."
    enabled: bool = setting(
        False, "node graph: the transfer arm's FVI node falls back to random if refused"
    )
    n_starts: int = setting(
        200,
        "random target start states of the paired roll-outs",
        range=(2, MAX_SAMPLES),
        why=SAMPLE_LIMIT_WHY,
    )
    horizon: int = setting(50, "roll-out length", unit="control steps", range=(1, 1_000_000))
    threshold: float = setting(
        0.0,
        "accept transfer when the score (lower bound of the reward gain / reward span) exceeds it",
        range=(-1.0, 1.0),
    )
    confidence: float = setting(
        0.95, "level of the one-sided lower bound of the reward gain", range=(0.5, 0.999999)
    )


@dataclass(frozen=True)
class FVIConfig(Section):
    """Algorithms 1 and 4 (fitted value iteration and its re-sampling loop)."""

    PREFIX: ClassVar[str] = "fvi."
    tol: float = setting(
        1e-4, "backup convergence: max|dPsi| <= tol max(1, max|Psi|)", range=POSITIVE
    )
    max_iter: int = setting(200, "backups per fit", range=(1, 1_000_000))
    rollout_length: int = setting(
        20, "states per roll-out when sampling by a policy", range=(1, 100_000)
    )
    outer_tol: float = setting(2e-2, "Algorithm 4 re-sampling convergence", range=POSITIVE)
    max_outer: int = setting(30, "Algorithm 4 cap on re-sampling rounds", range=(1, 100_000))
    sample_handling: str = setting(
        "accumulate",
        "Algorithm 4 fits the newest samples (replace) or the union of every round's (accumulate)",
        choices=SAMPLE_HANDLING,
    )
    stop: str = setting(
        "policy",
        "Algorithm 4 stop tests: psi; policy (also changed actions); "
        "policy_or_reward (also a stable monitor reward)",
        choices=STOP_TESTS,
    )
    policy_tol: float = setting(
        0.02, "policy test: share of changed greedy actions on the monitor", range=(0.0, 1.0)
    )
    reward_tol: float = setting(
        0.1,
        "policy_or_reward: change of the monitor reward",
        unit="reward units",
        range=(0.0, 1e12),
    )
    patience: int = setting(
        2, "policy test: settled rounds in a row that stop Algorithm 4", range=(1, 100_000)
    )


@dataclass(frozen=True)
class EvaluationConfig(Section):
    """How policies are evaluated and watched."""

    PREFIX: ClassVar[str] = "evaluation."
    n_starts: int = setting(
        1000, "evaluation start states", range=SAMPLE_RANGE, why=SAMPLE_LIMIT_WHY
    )
    monitor_starts: int = setting(
        200, "fixed states watched after every round", range=SAMPLE_RANGE, why=SAMPLE_LIMIT_WHY
    )
    horizon: int = setting(50, "evaluation horizon", unit="control steps", range=(1, 1_000_000))


@dataclass(frozen=True)
class ExperimentConfig(Section):
    """Everything an experiment's run is configured by (``config/<experiment>.yaml``)."""

    experiment: str = setting("mass_spring", "experiment name (label only)")
    seed: int = setting(0, "seed of every random stream of the run", range=(0, 2**31 - 1))
    samples: int = setting(
        1000,
        "n: target samples (n1 = n2 = m = f = n, Table 1)",
        range=SAMPLE_RANGE,
        why=SAMPLE_LIMIT_WHY,
    )
    gamma: float = setting(0.8, "discount of Algorithms 1 and 4", range=(0.0, 0.999999))
    source: SourceTaskConfig = section(SourceTaskConfig)
    target: TargetTaskConfig = section(TargetTaskConfig)
    mapping: MappingConfig = section(MappingConfig)
    transfer: TransferConfig = section(TransferConfig)
    guard: GuardConfig = section(GuardConfig)
    fvi: FVIConfig = section(FVIConfig)
    evaluation: EvaluationConfig = section(EvaluationConfig)

    @classmethod
    def from_yaml(cls, name_or_path: str) -> ExperimentConfig:
        """An experiment's parameter file (a name in EXPERIMENTS or a path), its values
        over the defaults; a message names the file and the parameter."""
        path = config_path(name_or_path)
        return cls.from_dict(load_parameters(path), where=f"{path}: ")

    def check(self) -> None:
        # the given common subspace must be one Algorithm 2 can embed: refused here, before
        # a run starts, not as a KD-tree traceback in the mapper (a node that learns its
        # systems from task descriptions has None here; chi checks its spaces itself)
        if self.mapping.subspace != "given" or None in (self.source.system, self.target.system):
            return
        from .common_subspace import pairing_problem
        from .tasks import system_class

        problem = pairing_problem(
            system_class(self.source.system["kind"]),
            system_class(self.target.system["kind"]),
            self.source.subspace,
            self.target.subspace,
        )
        if problem:
            raise ValueError(f"parameter 'target.subspace': {problem}")


ROLES = ("source", "target")


def typed_parameters(cls: type = ExperimentConfig, prefix: str = "") -> dict[str, Any]:
    """Every parameter of a config dataclass by its dotted name: ``{name: field}``
    (the systems' own parameters are their kinds', ``system_parameters``)."""
    out = {}
    for f in fields(cls):
        sub = f.metadata.get("section")
        if sub is not None:
            out.update(typed_parameters(sub, f"{prefix}{f.name}."))
        elif "description" in f.metadata:
            out[prefix + f.name] = f
    return out


def system_parameters(given: Mapping[str, Any]) -> dict[str, Any]:
    """``{'<role>.system.<name>': default}`` of both tasks' systems, each of the kind that
    ``given`` (flat parameters) names or of its role's default kind; ``kind`` included.
    ValueError names a kind that is no kind."""
    out = {}
    for role in ROLES:
        name = f"{role}.system.kind"
        default = getattr(ExperimentConfig(), role).system["kind"]
        kind = given.get(name, default)
        problem = check_value(name, kind, {}, default)
        if problem:
            raise ValueError(problem)
        try:
            defaults = flatten(system_defaults(kind))
        except ValueError as exc:
            raise ValueError(f"parameter '{name}': {exc}") from None
        out[name] = default
        out.update({f"{role}.system.{k}": v for k, v in defaults.items()})
    return out


def given_parameters_problem(
    given: Mapping[str, Any], options: Mapping[str, Sequence[Any]] | None = None
) -> str | None:
    """Why parameters given to a node (a params file's entries for it, ``-p``: flat
    ``{name: value}``) do not fit the typed config, or None.

    Every name must be an experiment parameter, a system parameter of its role's kind
    (``system_parameters``) or in ``options`` (``{name: [fields of the nodes that have
    it]}``), with a did-you-mean for a misspelt one; every value must be of its
    parameter's type, in its range and choices (for an option: of one node's field that
    has it), whether or not this node uses it: every node gets the whole file, and a
    wrong value must not start a graph in which only some nodes would refuse it.
    """
    experiment, options = typed_parameters(), options or {}
    try:
        systems = system_parameters(given)
    except ValueError as exc:
        return str(exc)
    known = set(experiment) | set(systems) | set(options)
    unknown = sorted(n for n in given if n not in known)
    if unknown:
        return (
            f"unknown parameter(s) {unknown} (params file or -p)"
            f"{did_you_mean(unknown, sorted(known))}"
        )
    for name, value in given.items():
        if name in experiment:
            f = experiment[name]
            problem = check_value(name, value, f.metadata, f.default)
        elif name in systems:
            problem = check_value(name, value, {}, systems[name])
        else:
            found = [check_value(name, value, f.metadata, f.default) for f in options[name]]
            problem = None if None in found else found[0]
        if problem:
            return problem
    return None


# -- the sample limit of a task and of a machine ------------------------------------------
def rows_per_sample(n_actions: int, use_successors: bool = True) -> int:
    """Rows per target sample of the node graph's largest request: Algorithm 1's model
    request (every sample's successors under each of the ``n_actions`` actions of A2) or
    chi's training set (the sample and, with ``use_successors``, its successor)."""
    return max(int(n_actions), 2 if use_successors else 1)


def sample_limit(n_actions: int, use_successors: bool = True) -> int:
    """The largest sample count of a target task with ``n_actions`` actions: what one
    message holds (``MAX_ROWS``) over ``rows_per_sample``, at most ``MAX_SAMPLES``."""
    return min(MAX_SAMPLES, MAX_ROWS // rows_per_sample(n_actions, use_successors))


# The counts of states the graph sends in one model request: parameter -> (the tasks whose
# model it asks, what it counts)
STATE_COUNTS = {
    "samples": (("target",), "samples"),
    "source.fvi_samples": (("source",), "samples"),
    "evaluation.n_starts": (ROLES, "start states"),
    "evaluation.monitor_starts": (ROLES, "start states"),
    "guard.n_starts": (("target",), "start states"),
}


def count_problem(
    name: str, n: int, role: str, n_actions: int, use_successors: bool = True
) -> str | None:
    """Why ``n`` of the count ``name`` (a key of ``STATE_COUNTS``) exceeds what one
    message of the graph holds for the ``role`` task with ``n_actions`` actions, or None
    (one line: the limit and why).  The target's ``samples`` also fill chi's training
    set (``rows_per_sample``)."""
    what = STATE_COUNTS[name][1]
    if name == "samples":
        per = rows_per_sample(n_actions, use_successors)
        limit = sample_limit(n_actions, use_successors)
    else:
        per, limit = n_actions, min(MAX_SAMPLES, MAX_ROWS // n_actions)
    if n <= limit:
        return None
    why = (
        f"one request asks the {role} task's model for the successors of all {what} under "
        f"each of its {n_actions} actions"
        if per == n_actions
        else "chi's training set holds every matched sample and its successor"
    )
    return (
        f"{name}={n}: at most {limit} for this {role} task: {why} ({per} rows per "
        f"{what[:-1]}), and one message holds at most {MAX_ROWS} rows "
        f"(msg_docs/README.md, Limits)"
    )


def available_memory() -> int | None:
    """This machine's available memory in bytes (Linux' MemAvailable), or None."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            info = dict(line.split(":", 1) for line in f)
        return int(info["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return None


def samples_problem(
    config: ExperimentConfig,
    processes: int,
    who: str,
    available: int | None = None,
) -> str | None:
    """Why ``config.samples`` cannot run, one line with the limit and why, or None:
    beyond the target task's ``sample_limit``, or more than ``processes`` target FVI
    runs at once (``who`` names them, e.g. "the three target FVI nodes") can hold in
    ``available`` bytes (default: ``available_memory()``; None: not checked).

    The memory is a lower bound: each run's sample sets with their successors and
    features (float64) in the rounds that must run (two when samples accumulate)."""
    from .features import Features
    from .tasks import make_system

    systems = {r: make_system(**getattr(config, r).system) for r in ROLES}
    for name, (roles, _) in STATE_COUNTS.items():
        section, _, key = name.rpartition(".")
        value = getattr(getattr(config, section) if section else config, key)
        for r in roles:
            problem = count_problem(
                name, value, r, systems[r].n_actions, config.mapping.use_successors
            )
            if problem:
                return problem
    target = systems["target"]
    A, d, n = target.n_actions, target.state_dim, config.samples
    available = available_memory() if available is None else available
    if available is None:
        return None
    p = Features.for_system(config.target.features, target).n_features
    rounds = 2 if config.fvi.sample_handling == "accumulate" else 1
    per_sample = processes * 8 * rounds * (A + 1) * (p + d)
    if n * per_sample <= available:
        return None
    return (
        f"samples={n}: at most {available // per_sample} on this machine: {who} need at "
        f"least {n * per_sample / 2**30:.1f} GiB ({rounds} round(s) of n x (|A2| + 1) = "
        f"{A + 1} states and their {p} features, float64, each), more than the "
        f"{available / 2**30:.1f} GiB available here"
    )


def apply_overrides(config: Section, assignments: Sequence[str]) -> Section:
    """A copy of ``config`` with ``key.sub=value`` assignments applied (values read as
    YAML, as ``ros2 param set`` does); a key must be a parameter of the config."""
    known = config.to_parameters()
    changes = {}
    for a in assignments:
        name, sep, text = a.partition("=")
        if not sep or not name:
            raise ValueError(f"--set: expected KEY=VALUE, got {a!r}")
        if name not in known:
            raise ValueError(f"--set: unknown parameter {name!r}{did_you_mean([name], known)}")
        changes[name] = yaml.load(text, Loader=_RosYamlLoader)
    try:
        return config.with_values(changes)
    except ValueError as exc:
        raise ValueError(f"--set: {exc}") from None
