"""The task description: what a simulator tells the graph of its task, validated once.

A simulator publishes ``System.describe()`` plus its role, the common subspace S_c and the
feature set as JSON (``cst_ros.ros.messages`` converts the message); every node that takes
it builds a ``TaskDescription``, whose construction checks every field a node uses for
type, length and consistency, and raises ``ValueError`` naming the field. It is read as the
JSON object it came from (a ``Mapping``: ``d["state_names"]``, ``d.get("substeps", 1)``),
optional fields that were not sent being absent.

Import cost: no scipy at import time (the ROS 2 launch file imports the wire protocol, and
so this module, in ros2cli's own Python); the systems are imported where a kind is checked.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import MISSING, InitVar, dataclass, field, fields
from typing import Any

from ._validation import (
    is_json_number,
    json_bool,
    json_choice,
    json_integer,
    json_names,
    json_numbers,
    shown,
)
from .features import FEATURE_SETS, is_feature_set

# -- limits on what a node accepts (msg_docs/README.md, "Limits") --------------------------
MAX_STATE_DIM = 16  # the tasks have 2-4; polynomial features grow as d^4
MAX_ACTIONS = 64
MAX_NAME_CHARS = 64
MAX_KIND_CHARS = 256  # 'package.module:Class' or 'gymnasium:<env id>'
MAX_DT = 3600.0  # s
MAX_SUBSTEPS = 10_000
MAX_TRANSITIONS = 10**8  # the largest n_transitions a simulator accepts
ROLES = ("source", "target")
WHAT = "task description"


class _Unset:
    """The value of an optional field that was not sent (a null that was is a bad value)."""

    def __bool__(self) -> bool:
        return False

    def __repr__(self) -> str:
        return "UNSET"


UNSET: Any = _Unset()


def check_names(what: str, key: str, value: object, **kw: Any) -> list:
    """A list of state variable names (``kw``: ``allow_empty``, ``within``)."""
    return json_names(
        f"{what}: '{key}'",
        value,
        max_count=MAX_STATE_DIM,
        max_chars=MAX_NAME_CHARS,
        within_name="state_names",
        **kw,
    )


def check_space(what: str, d: Mapping) -> tuple[list, list, list]:
    """(state_names, angle_names, subspace) of ``d``: what Algorithm 2 needs of a task."""
    names = check_names(what, "state_names", d.get("state_names"))
    angles = check_names(what, "angle_names", d.get("angle_names"), allow_empty=True, within=names)
    subspace = check_names(what, "subspace", d.get("subspace"), within=names)
    return names, angles, subspace


@dataclass(frozen=True, eq=False)
class TaskDescription(Mapping):
    """One task as a simulator describes it; optional fields are UNSET where not sent.

    state_names, angle_names, subspace : variables, angles [rad] among them, and S_c's.
    actions : (|A|,) the discrete action set; dt : s per control step.
    state_low, state_high : (d,) the box start states are sampled in.
    features : the feature set of its FVI. ``extra``: every other key, as sent.
    ``allow_modules``: ``package.module:Class`` kinds the receiving node's own parameters
    name (the only module kinds it may import, ``core.tasks.kind_allowed``).
    """

    role: str
    kind: str
    state_names: list
    angle_names: list
    actions: list
    dt: float
    state_low: list
    state_high: list
    subspace: list
    features: str
    state_units: list = UNSET
    substeps: int = UNSET
    transition_reward: bool = UNSET
    terminal: bool = UNSET
    score_metric: str = UNSET
    max_episode_steps: int = UNSET
    start_states: str = UNSET
    seed: int = UNSET
    samples: int = UNSET
    transitions: int = UNSET
    params: dict = UNSET
    extra: dict = field(default_factory=dict)
    allow_modules: InitVar[Sequence[str]] = ()

    @classmethod
    def from_dict(
        cls, d: object, role: str | None = None, allow_modules: Sequence[str] = ()
    ) -> TaskDescription:
        """The description of a decoded JSON object (ValueError naming what is wrong);
        ``role``, if given, is the one of the topic it came on and must be its own."""
        if not isinstance(d, dict):
            raise ValueError(f"{WHAT}: expected a JSON object, got {type(d).__name__}")
        missing = [f.name for f in _REQUIRED if f.name not in d]
        if missing:
            raise ValueError(f"{WHAT}: missing keys {missing}")
        # before any other field: a description on the wrong topic says so first
        json_choice(f"{WHAT}: 'role'", d["role"], ROLES)
        if role is not None and d["role"] != role:
            raise ValueError(f"{WHAT}: 'role' is {d['role']!r} on the {role} topic")
        known = {k: v for k, v in d.items() if k in _FIELDS}
        extra = {k: v for k, v in d.items() if k not in _FIELDS}
        return cls(**known, extra=extra, allow_modules=tuple(allow_modules))

    def __post_init__(self, allow_modules: Sequence[str]) -> None:
        # scipy (the systems): not at import time (module docstring)
        from .systems import SCORE_METRICS
        from .tasks import kind_allowed

        items = {f.name: getattr(self, f.name) for f in _FIELD_LIST}
        object.__setattr__(
            self, "_items", {k: v for k, v in items.items() if v is not UNSET} | self.extra
        )
        what = WHAT
        json_choice(f"{what}: 'role'", self.role, ROLES)
        if not isinstance(self.kind, str) or len(self.kind) > MAX_KIND_CHARS:
            raise ValueError(
                f"{what}: 'kind' must be a string of at most {MAX_KIND_CHARS} characters, "
                f"got {shown(self.kind)}"
            )
        problem = kind_allowed(self.kind, allow_modules)
        if problem:
            raise ValueError(f"{what}: 'kind': {problem}")
        names = check_names(what, "state_names", self.state_names)
        units = self.state_units
        if units is not UNSET and (
            not isinstance(units, list)
            or len(units) != len(names)
            or not all(isinstance(u, str) for u in units)
        ):
            raise ValueError(
                f"{what}: 'state_units' must be a list of {len(names)} strings, got {shown(units)}"
            )
        check_space(what, self)
        actions = json_numbers(f"{what}: 'actions'", self.actions)
        if len(actions) > MAX_ACTIONS or len(set(actions)) != len(actions):
            raise ValueError(
                f"{what}: 'actions' must be 1-{MAX_ACTIONS} distinct values, got {shown(actions)}"
            )
        if not is_json_number(self.dt) or not 0 < self.dt <= MAX_DT:
            raise ValueError(
                f"{what}: 'dt' must be a number in (0, {MAX_DT:g}] s, got {shown(self.dt)}"
            )
        if self.substeps is not UNSET:
            json_integer(f"{what}: 'substeps'", self.substeps, 1, MAX_SUBSTEPS)
        low = json_numbers(f"{what}: 'state_low'", self.state_low, length=len(names))
        high = json_numbers(f"{what}: 'state_high'", self.state_high, length=len(names))
        if any(h <= lo for lo, h in zip(low, high)):
            raise ValueError(f"{what}: every 'state_high' entry must exceed 'state_low'")
        if not isinstance(self.features, str) or not is_feature_set(self.features):
            raise ValueError(
                f"{what}: 'features' must be one of {list(FEATURE_SETS)} or a grid name "
                f"hat<k> / rbf<k>, got {shown(self.features)}"
            )
        for key in ("transition_reward", "terminal"):
            if getattr(self, key) is not UNSET:
                json_bool(f"{what}: '{key}'", getattr(self, key))
        if self.score_metric is not UNSET:
            json_choice(f"{what}: 'score_metric'", self.score_metric, SCORE_METRICS)
        if self.max_episode_steps is not UNSET:
            json_integer(
                f"{what}: 'max_episode_steps'", self.max_episode_steps, 1, MAX_TRANSITIONS
            )
        if self.start_states is not UNSET:
            json_choice(
                f"{what}: 'start_states'", self.start_states, ("box", "own"), "'box' or 'own'"
            )
        for key in ("seed", "samples", "transitions"):
            if getattr(self, key) is not UNSET:
                json_integer(f"{what}: '{key}'", getattr(self, key))
        self._check_params(allow_modules)

    def _check_params(self, allow_modules: Sequence[str]) -> None:
        """``params``: the system's constructor parameters, an object (optional for the
        paper's tasks).  With them the nodes rebuild the system for its own parts (the
        reward, process noise, terminal states, its own start states), so where they are
        given, or such a part is needed, they must build one."""
        if self.params is not UNSET and not isinstance(self.params, dict):
            raise ValueError(f"{WHAT}: 'params' must be a JSON object, got {shown(self.params)}")
        if self.params is UNSET and not (
            self.transition_reward or self.terminal or self.start_states == "own"
        ):
            return
        from .tasks import make_system

        try:
            make_system(self.kind, allow_modules=allow_modules, **(self.params or {}))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{WHAT}: 'params' do not build a {self.kind}: {exc}") from None

    # the JSON object it came from: what the nodes read
    def __getitem__(self, key: str) -> Any:
        return self._items[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)


_FIELD_LIST = [f for f in fields(TaskDescription) if f.name != "extra"]
_FIELDS = {f.name for f in _FIELD_LIST}
_REQUIRED = [f for f in _FIELD_LIST if f.default is MISSING and f.default_factory is MISSING]
