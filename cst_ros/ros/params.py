"""ROS parameters declared from the core's config dataclasses, and the YAML reader.

Declaring::

    @dataclass(frozen=True)
    class Rates(Section):
        rate_hz: float = setting(50.0, "publish rate", unit="Hz", range=(1.0, 1000.0),
                                 read_only=False)

    rates = declare_section(node, Rates)            # Rates(rate_hz=...) as the node got it
    mapping = declare_section(node, MappingConfig)  # the 'mapping.*' parameters

The dataclass field (``cst_ros.core.config.setting``) is the one home of a parameter's
default, unit, range, choices and description.  Here it becomes a ``ParameterDescriptor``
(description with the unit and choices, ``FloatingPointRange`` / ``IntegerRange``,
``read_only``), so ``ros2 param describe`` shows it and rclpy itself refuses a value of the
wrong type, out of range or read-only.  What a descriptor cannot express (choices, ranges
of list elements, finiteness, cross-field checks) is the dataclass's own validation, run on
the start-up values and on every later change; a refused change returns
``SetParametersResult(successful=False, reason=...)`` and logs one warning.

:func:`load_param_file` (from :mod:`cst_ros.core.config`, re-exported here) needs only
PyYAML, not rclpy, so non-ROS code reads the same config files.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from cst_ros.core.config import (  # noqa: F401 - load_param_file: the one YAML reader
    Section,
    check_value,
    describe,
    load_param_file,
    parameter_fields,
    value_kind,
)

if TYPE_CHECKING:  # rclpy only for the hints: this module imports without ROS
    from rclpy.node import Node


def descriptor(name: str, f: dataclasses.Field) -> Any:
    """The ``ParameterDescriptor`` of the config field ``f`` declared as ``name``."""
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    meta = f.metadata
    d = ParameterDescriptor(name=name, description=describe(f), read_only=meta["read_only"])
    # Descriptor ranges apply to scalars only in ROS; list elements are checked by the
    # dataclass (on start-up and in the on-set callback).
    if meta.get("range") is not None and not isinstance(f.default, (list, tuple)):
        low, high = meta["range"]
        if value_kind(name, f.default) is float:
            d.floating_point_range = [
                FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)
            ]
        else:
            d.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=1)]
    return d


def plain(value: Any) -> Any:
    """A parameter value as plain Python (rclpy returns arrays as array.array / numpy)."""
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        return value
    return [v.item() if hasattr(v, "item") else v for v in value]


def _declare(node: Node, name: str, default: Any, desc) -> Any:
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

    default = list(default) if isinstance(default, tuple) else default
    try:
        return plain(node.declare_parameter(name, default, desc).value)
    except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
        raise ValueError(f"parameter '{name}': invalid start-up value: {exc}") from None


def declare_section(
    node: Node,
    cls: type[Section],
    prefix: str | None = None,
    names: Iterable[str] | None = None,
    extra: dict | None = None,
) -> Section:
    """Declare the parameters of the config dataclass ``cls`` on ``node`` and return the
    instance built from their values (read back with ``get_parameters_by_prefix``).

    Parameters
    ----------
    node : cst_ros.ros.node.CstNode
        Its ``parameter_guard`` checks later changes of the values.
    cls : a ``Section`` subclass
    prefix : str, optional
        Dotted prefix of the names (default ``cls.PREFIX``, e.g. ``"mapping."``).
    names : iterable of str, optional
        Only these fields (the others keep their defaults and are not declared).
    extra : dict, optional
        Values of fields that are not ROS parameters of this node (e.g. a task's
        ``system=None``: the node learns the system from its task description).

    Raises
    ------
    ValueError
        A start-up value is invalid (the message names the parameter and why).
    """
    prefix = cls.PREFIX if prefix is None else prefix
    chosen = [f for f in parameter_fields(cls) if names is None or f.name in set(names)]
    for f in chosen:
        _declare(node, prefix + f.name, f.default, descriptor(prefix + f.name, f))
    got = node.get_parameters_by_prefix(prefix.rstrip("."))
    values = {f.name: plain(got[f.name].value) for f in chosen}
    extra = dict(extra or {})
    try:
        instance = cls(**values, **extra)
    except ValueError as exc:
        raise ValueError(f"invalid start-up value: {exc}") from None
    node.parameter_guard.add({prefix + f.name: (cls, prefix, f, extra) for f in chosen})
    return instance


def declare_system(node: Node, prefix: str, default_kind: str) -> dict:
    """Declare a task's system read-only: ``<prefix>kind`` (any kind of
    ``cst_ros.core.tasks``: built-in, ``gymnasium:<env id>``, an entry point, or
    ``package.module:Class`` — this node's own parameter, so it may be imported) and
    ``<prefix><arg>`` for every constructor parameter of that kind (its defaults fix the
    types; a gymnasium kind's ``env_kwargs.<name>`` each); return
    ``{"kind": kind, arg: value, ...}`` (``env_kwargs`` nested)."""
    from rcl_interfaces.msg import ParameterDescriptor

    from cst_ros.core.config import flatten, unflatten
    from cst_ros.core.tasks import known_kinds, system_defaults

    name = prefix + "kind"
    desc = ParameterDescriptor(
        name=name,
        description=(
            f"system kind: one of {', '.join(known_kinds())}, or package.module:Class "
            f"(a cst_ros.core.systems.System subclass; docs/tasks.md)"
        ),
        read_only=True,
    )
    kind = _declare(node, name, default_kind, desc)
    problem = check_value(name, kind, {}, default_kind)
    if problem:
        raise ValueError(f"invalid start-up value: {problem}")
    try:
        defaults = flatten(system_defaults(kind))
    except ValueError as exc:
        raise ValueError(f"invalid start-up value: parameter '{name}': {exc}") from None
    values = {}
    for arg, default in defaults.items():
        name = prefix + arg
        desc = ParameterDescriptor(
            name=name, description=f"{kind} parameter {arg}", read_only=True
        )
        values[arg] = _declare(node, name, default, desc)
        problem = check_value(name, values[arg], {}, default)
        if problem:
            raise ValueError(f"invalid start-up value: {problem}")
    return {"kind": kind, **unflatten(values)}


# -- what rcl makes of -p: a value of another type does not replace an earlier one ---------
# rcl keeps one slot per type in each parameter's variant (rcl_yaml_param_parser's
# parse_value) and rclpy reads the first slot that is set, in this order: a -p value of a
# later type than the params file's (``-p mass2:=heavy`` beside the file's ``1.0``) is
# dropped without a word.  The -p rules are therefore read here as rcl reads them, and one
# whose type is not the one the node got is refused (``shadowed_rules``).
_RCL_ORDER = ("bool", "integer", "double", "string")
_BOOL_WORDS = {
    **dict.fromkeys(("Y", "y", "yes", "Yes", "YES", "true", "True", "TRUE", "on", "On", "ON"), 1),
    **dict.fromkeys(
        ("N", "n", "no", "No", "NO", "false", "False", "FALSE", "off", "Off", "OFF"), 0
    ),
}
_INT = re.compile(r"[+-]?(?:0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)\Z")  # strtol, base 0
_FLOAT = re.compile(
    r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|inf(?:inity)?|nan)\Z", re.I
)
_SPECIAL = re.compile(r"[+-]?\.(?:inf|Inf|INF)\Z|\.(?:nan|NaN|NAN)\Z")


def rcl_scalar(text: str, quoted: bool = False) -> Any:
    """A YAML scalar as rcl types it (``get_value``): bool words, then a C integer
    (``strtol``, base 0: 0x10, 010), then a double (``strtod``, ``.inf``, ``.nan``), else a
    string; quoted: always a string."""
    if quoted:
        return text
    if text in _BOOL_WORDS:
        return bool(_BOOL_WORDS[text])
    if _INT.match(text):
        digits = text.lstrip("+-")
        sign = -1 if text.startswith("-") else 1
        if digits[:2] in ("0x", "0X"):
            value = int(digits, 16)
        elif len(digits) > 1 and digits[0] == "0":
            value = int(digits, 8)
        else:
            value = int(digits)
        if -(2**63) <= sign * value < 2**63:  # beyond: strtol's ERANGE, strtod's turn
            return sign * value
    if _SPECIAL.match(text):
        return float(text.replace(".", "", 1))
    if _FLOAT.match(text):
        value = float(text)
        # strtod's ERANGE (an overflow, or a non-zero result below the normal doubles)
        # makes it a string
        overflow = math.isinf(value) and "inf" not in text.lower()
        underflow = abs(value) < sys.float_info.min and re.split("[eE]", text)[0].strip("+-0.")
        if not (overflow or underflow):
            return value
    return text


def rcl_value(text: str) -> Any:
    """The value of a ``-p name:=text`` rule as rcl parses it: a YAML scalar or a flow
    sequence of scalars, each typed by :func:`rcl_scalar`."""
    import yaml

    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError:
        return text
    if isinstance(node, yaml.ScalarNode):
        return rcl_scalar(node.value, node.style in ("'", '"'))
    if isinstance(node, yaml.SequenceNode) and all(
        isinstance(v, yaml.ScalarNode) for v in node.value
    ):
        return [rcl_scalar(v.value, v.style in ("'", '"')) for v in node.value]
    return text


def rcl_type(value: Any) -> str:
    """The slot of an rcl variant that ``value`` fills (``double``, ``string_array``...)."""
    if isinstance(value, (list, tuple)):
        return (rcl_type(value[0]) if value else "empty") + "_array"
    for name, t in zip(_RCL_ORDER, (bool, int, float, str)):
        if type(value) is t:
            return name
    return type(value).__name__


def command_line_rules(argv: Sequence[str], node_fqn: str) -> dict[str, tuple[str, Any]]:
    """The ``-p``/``--param`` rules of ``argv``'s ``--ros-args`` that apply to the node
    ``node_fqn`` (no node prefix, or one naming it), the last one of each name:
    ``{name: (rule text, value as rcl parses it)}``."""
    from cst_ros.core.config import node_pattern

    rules, inside, i = {}, False, 0
    argv = list(argv)
    while i < len(argv):
        arg = argv[i]
        if arg == "--ros-args":
            inside = True
        elif arg == "--":
            inside = False
        elif inside and arg in ("-p", "--param") and i + 1 < len(argv):
            i += 1
            rule = argv[i]
            left, sep, text = rule.partition(":=")
            node, _, name = left.rpartition(":")
            if sep and (not node or node_pattern(node).match(node_fqn)):
                rules[name] = (rule, rcl_value(text))
        elif inside and arg in _ROS_FLAGS_WITH_VALUE:
            i += 1
        i += 1
    return rules


_ROS_FLAGS_WITH_VALUE = (
    "-r",
    "--remap",
    "--params-file",
    "-e",
    "--enclave",
    "--log-level",
    "--log-config-file",
)


def shadowed_rules(
    argv: Sequence[str], node_fqn: str, given: Mapping[str, Any]
) -> dict[str, tuple[str, Any]]:
    """The ``-p`` rules of ``argv`` for ``node_fqn`` whose value rcl did not apply: the
    node got (``given``, rclpy's parameter overrides) a value of another type for that
    name, an earlier one (a params file's) that a value of a later type does not replace.
    ``{name: (rule text, the value the rule gives)}``."""
    return {
        name: (rule, value)
        for name, (rule, value) in command_line_rules(argv, node_fqn).items()
        if name in given and rcl_type(given[name]) != rcl_type(value)
    }


class ParameterGuard:
    """Checks later changes of a node's declared parameters by their dataclass
    (``CstNode.parameter_guard``; :func:`declare_section` adds to it).

    One pair of callbacks per node, however many sections are declared: rclpy
    concatenates what every pre-set callback returns, so a second pair made each change
    arrive twice (4 calls: 4 copies in /parameter_events, 4 log lines).
    """

    def __init__(self, node: Node):
        self.node = node
        self.fields: dict = {}  # name -> (section class, prefix, field, extra)
        self._installed = False

    def add(self, new: dict) -> None:
        """Guard the parameters of ``new`` too (``{name: (cls, prefix, field, extra)}``)."""
        self.fields.update(new)
        if not self._installed:
            self._installed = True
            self.node.add_pre_set_parameters_callback(self._pre_set)
            self.node.add_on_set_parameters_callback(self._on_set)

    def _problem(self, q) -> str | None:
        cls, prefix, f, extra = self.fields[q.name]
        found = check_value(q.name, plain(q.value), f.metadata, f.default)
        if found is None:  # the cross-field checks of the section with the new value
            current = {
                g.name: plain(self.node.get_parameter(prefix + g.name).value)
                for g in parameter_fields(cls)
                if prefix + g.name in self.fields and self.node.has_parameter(prefix + g.name)
            }
            try:
                cls(**{**current, **extra, f.name: plain(q.value)})
            except ValueError as exc:
                found = str(exc)
        return found

    def _pre_set(self, parameters):
        # rclpy applies the descriptor (range, read-only, type) after this callback and
        # before the on-set ones, and does not log its refusals: this logs every refused
        # change with one line.
        for q in parameters:
            if q.name not in self.fields:
                continue
            found = (
                f"parameter '{q.name}' is read-only"
                if self.fields[q.name][2].metadata["read_only"]
                else self._problem(q)
            )
            if found:
                self.node.get_logger().warning(f"rejected parameter change: {found}")
        return parameters

    def _on_set(self, parameters):
        from rcl_interfaces.msg import SetParametersResult

        # only what the descriptor cannot say: choices, list elements, finiteness
        found = [p for p in (self._problem(q) for q in parameters if q.name in self.fields) if p]
        if found:
            return SetParametersResult(successful=False, reason="; ".join(found))
        return SetParametersResult(successful=True)
