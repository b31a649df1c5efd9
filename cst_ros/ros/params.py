"""Declarative ROS parameters and a reader for ``ros__parameters`` YAML files.

Declaring::

    SPECS = [
        Param('rate_hz', 50.0, 'publish rate [Hz]', range=(1.0, 1000.0)),
        Param('horizon', 100, 'steps per episode', range=(1, 10_000)),
        Param('task', 'cartpole', 'task name', choices=('cartpole', 'pendulum'),
              read_only=True),
    ]
    values = declare_params(node, SPECS)      # {'rate_hz': 50.0, ...}

Ranges go into the ``ParameterDescriptor`` (so ``ros2 param describe`` shows
them) and are checked again, with choices and finiteness, on every later
change; a rejected change returns ``SetParametersResult(successful=False,
reason=...)`` and logs a warning.

:func:`load_param_file` (from :mod:`cst_ros.core.config`, re-exported here) needs
only PyYAML, not rclpy, so non-ROS code reads the same config files.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from cst_ros.core.config import load_param_file  # noqa: F401 - the one YAML reader, re-exported

_SCALARS = (bool, int, float, str)


@dataclass(frozen=True)
class Param:
    """One parameter: ``name`` may be dotted (``'model.gamma'``).

    Parameters
    ----------
    name : str
    default : bool, int, float, str or non-empty list of one of them
        Fixes the parameter type (ROS parameters are statically typed: a YAML
        ``1`` for a float parameter is an error, write ``1.0``).
    description : str
    range : (low, high), optional
        Inclusive bounds for int/float values (each element of a list).
    read_only : bool
        Settable only at start-up (command line, params file).
    choices : sequence of str, optional
        Allowed values of a string parameter.
    """

    name: str
    default: Any
    description: str = ""
    range: tuple[float, float] | None = None
    read_only: bool = False
    choices: Sequence[str] | None = None

    def __post_init__(self):
        kind = self.kind
        if self.range is not None:
            if kind not in (int, float):
                raise ValueError(
                    f"parameter '{self.name}': range needs an int or float "
                    f"default, got {self.default!r}"
                )
            low, high = self.range
            if not low <= high:
                raise ValueError(f"parameter '{self.name}': range {self.range} is empty")
        if self.choices is not None and kind is not str:
            raise ValueError(
                f"parameter '{self.name}': choices need a str default, got {self.default!r}"
            )
        problem = self.check(self.default)
        if problem:
            raise ValueError(f"default: {problem}")

    @property
    def kind(self) -> type:
        """Element type: bool, int, float or str."""
        value = self.default
        if isinstance(value, (list, tuple)):
            if not value:
                raise ValueError(f"parameter '{self.name}': an empty list default has no type")
            value = value[0]
        for t in _SCALARS:  # bool first: bool is a subclass of int
            if type(value) is t:
                return t
        raise ValueError(f"parameter '{self.name}': unsupported default {self.default!r}")

    def check(self, value) -> str | None:
        """Why ``value`` is not acceptable, or None if it is."""
        is_list = isinstance(self.default, (list, tuple))
        items = value if is_list and isinstance(value, (list, tuple)) else [value]
        if is_list != isinstance(value, (list, tuple)):
            return (
                f"parameter '{self.name}': expected {'a list' if is_list else 'a scalar'}, "
                f"got {value!r}"
            )
        for item in items:
            if type(item) is not self.kind:
                return f"parameter '{self.name}': expected {self.kind.__name__}, got {item!r}"
            if self.kind is float and not math.isfinite(item):
                return f"parameter '{self.name}': expected a finite value, got {item!r}"
            if self.range is not None and not self.range[0] <= item <= self.range[1]:
                return (
                    f"parameter '{self.name}': {item!r} out of range "
                    f"[{self.range[0]}, {self.range[1]}]"
                )
            if self.choices is not None and item not in self.choices:
                return f"parameter '{self.name}': {item!r} not one of {list(self.choices)}"
        return None


def _descriptor(spec: Param):
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    description = spec.description
    if spec.choices is not None:
        description = f"{description} (one of: {', '.join(spec.choices)})".lstrip()
    descriptor = ParameterDescriptor(
        name=spec.name, description=description, read_only=spec.read_only
    )
    # Descriptor ranges only apply to scalars in ROS; list elements are
    # checked by the set-parameters callback alone.
    if spec.range is not None and not isinstance(spec.default, (list, tuple)):
        low, high = spec.range
        if spec.kind is float:
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)
            ]
        else:
            descriptor.integer_range = [
                IntegerRange(from_value=int(low), to_value=int(high), step=1)
            ]
    return descriptor


def declare_params(node, specs: Iterable[Param]) -> dict[str, Any]:
    """Declare ``specs`` on ``node`` and guard later changes.

    Start-up values (params file, ``-p name:=value``) are validated too.

    Returns
    -------
    dict
        Parameter name -> current value (lists as Python lists).

    Raises
    ------
    ValueError
        A start-up value is invalid (message names the parameter and why).
    """
    from rcl_interfaces.msg import SetParametersResult
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

    new = {s.name: s for s in specs}
    # One pair of callbacks per node, however often declare_params is called: rclpy
    # concatenates what every pre-set callback returns, so a second pair made each
    # change arrive twice (4 calls: 4 copies in /parameter_events, 4 log lines).
    specs = getattr(node, "_cst_param_specs", None)
    first_call = specs is None
    if first_call:
        specs = node._cst_param_specs = {}
    values = {}
    for spec in new.values():
        default = list(spec.default) if isinstance(spec.default, tuple) else spec.default
        try:
            param = node.declare_parameter(spec.name, default, _descriptor(spec))
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise ValueError(f"parameter '{spec.name}': invalid start-up value: {exc}") from None
        value = _plain(param.value)
        problem = spec.check(value)
        if problem:
            raise ValueError(f"invalid start-up value: {problem}")
        values[spec.name] = value
        specs[spec.name] = spec
    if not first_call:
        return values
    log = node.get_logger()

    def problems(parameters) -> list[str]:
        return [
            p
            for p in (specs[q.name].check(_plain(q.value)) for q in parameters if q.name in specs)
            if p
        ]

    def pre_set(parameters):
        # rclpy applies the descriptor (range, read-only, type) before the
        # on-set callbacks and does not log its refusals; logging here covers
        # every refused change with one line.
        for q in parameters:
            spec = specs.get(q.name)
            if spec is None:
                continue
            problem = spec.check(_plain(q.value))
            if spec.read_only:
                problem = f"parameter '{q.name}' is read-only"
            if problem:
                log.warning(f"rejected parameter change: {problem}")
        return parameters

    def on_set(parameters):
        found = problems(parameters)
        if found:
            return SetParametersResult(successful=False, reason="; ".join(found))
        return SetParametersResult(successful=True)

    node.add_pre_set_parameters_callback(pre_set)
    node.add_on_set_parameters_callback(on_set)
    return values


def _plain(value):
    # rclpy returns array parameters as array.array / numpy arrays.
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        return value
    return [v.item() if hasattr(v, "item") else v for v in value]
