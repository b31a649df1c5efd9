"""A node's ``--help``: its usage and its parameters, from the typed config; starts nothing.

``cst-ros run <node> --help`` and ``ros2 run cst_ros <node> --help`` reach the same entry
point (the node's ``main``), which prints :func:`node_help` instead of starting the node
when :func:`help_requested` (docs/cli.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from cst_ros.core.config import POSITIVE, ExperimentConfig, describe, parameter_fields

_TYPES = {bool: "bool", int: "integer", float: "double", str: "string"}


def help_requested(argv: Sequence[str]) -> bool:
    """Whether ``-h`` / ``--help`` is among a node's own arguments: ``argv`` is the whole
    command line (the program first), the ROS arguments after ``--ros-args`` do not count."""
    own = list(argv[1:])
    if "--ros-args" in own:
        own = own[: own.index("--ros-args")]
    return "-h" in own or "--help" in own


def node_options(node_class: object) -> tuple[type, ...]:
    """The config dataclasses of a node class's own parameters: its ``OPTIONS``."""
    return tuple(getattr(node_class, "OPTIONS", ()))


def parameter_lines(cls: type, prefix: str = "") -> list[str]:
    """One line per parameter of the config dataclass ``cls`` (nested sections under their
    dotted prefix): name, type, default, range, whether it can change at run time, and the
    description with its unit and choices."""
    lines = []
    for f in parameter_fields(cls):
        default = f.default
        scalar = default[0] if isinstance(default, (list, tuple)) and default else default
        kind = _TYPES.get(type(scalar), type(scalar).__name__)
        if isinstance(default, (list, tuple)):
            kind, default = f"{kind} array", list(default)
        facts = [kind, f"default {default!r}"]
        if f.metadata.get("range") == POSITIVE:
            facts.append("> 0")
        elif f.metadata.get("range") is not None:
            low, high = f.metadata["range"]
            facts.append(f"in [{low:g}, {high:g}]" if kind == "double" else f"in [{low}, {high}]")
        if not f.metadata.get("read_only", True):
            facts.append("settable at run time")
        lines.append(f"  {prefix}{f.name} ({', '.join(facts)}): {describe(f)}")
    for f in dataclasses.fields(cls):
        sub = f.metadata.get("section")
        if sub is not None:
            lines += parameter_lines(sub, f"{prefix}{f.name}.")
    return lines


def node_help(
    name: str, doc: str | None, options: Sequence[type] = (), experiment: bool = True
) -> str:
    """The ``--help`` text of the node executable ``name``: its usage, ``doc`` (the node
    module's docstring: what it subscribes, publishes and serves), its own parameters (the
    ``options`` config dataclasses) and, with ``experiment``, the experiment's."""
    ros_args = "-r __ns:=/<role> --params-file FILE " if experiment else ""
    parts = [
        f"usage: {name} [--help] [--ros-args {ros_args}-p NAME:=VALUE ...]\n(also "
        f"`cst-ros run {name} ...` and `ros2 run cst_ros {name} ...`)",
    ]
    if doc:
        parts.append(doc.strip())
    for cls in options:
        parts.append(f"its parameters ({cls.__name__}):\n" + "\n".join(parameter_lines(cls)))
    if not experiment:
        return "\n\n".join(parts)
    parts.append(
        "the experiment's parameters (every node is given the experiment file, e.g. "
        "--params-file config/mass_spring.yaml, and reads those it uses; a float needs a "
        "decimal point):\n"
        + "\n".join(parameter_lines(ExperimentConfig))
        + "\n  source.system.kind, target.system.kind and that kind's own constructor "
        "parameters (source.system.<name>): docs/tasks.md"
    )
    return "\n\n".join(parts)
