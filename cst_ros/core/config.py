"""Experiment configuration: the ROS 2 parameter files in ``config/`` read without ROS.

A file holds ``/**:`` (or a node name) -> ``ros__parameters:`` -> nested keys.  Nested
keys are what ROS turns into dotted parameter names; ``flatten`` gives that view.
"""

import os
import re
import sys
from pathlib import Path
from typing import Any

import yaml

EXPERIMENTS = ("mass_spring", "pendulum_cartpole")


def config_dir():
    """The installed ``share/cst_ros/config`` or, from a source checkout, ``config/``."""
    candidates = [
        os.path.join(sys.prefix, "share", "cst_ros", "config"),
        os.path.join(os.path.dirname(__file__), "..", "..", "config"),
    ]
    try:  # a colcon/ROS install: the ament index knows the share directory
        from ament_index_python.packages import get_package_share_directory

        candidates.insert(0, os.path.join(get_package_share_directory("cst_ros"), "config"))
    except Exception:  # noqa: BLE001 - not installed through ament: fall back to the others
        pass
    for c in candidates:
        if os.path.isfile(os.path.join(c, "mass_spring.yaml")):
            return os.path.abspath(c)
    raise FileNotFoundError(f"cst_ros config directory not found; looked in {candidates}")


def config_path(name_or_path):
    """Path of an experiment's file: an existing path, or a name in EXPERIMENTS."""
    if os.path.isfile(name_or_path):
        return name_or_path
    if name_or_path in EXPERIMENTS:
        return os.path.join(config_dir(), f"{name_or_path}.yaml")
    raise ValueError(f"experiment: {name_or_path!r} is neither a file nor one of {EXPERIMENTS}")


def load_parameters(name_or_path, node_name=None):
    """The nested ``ros__parameters`` of a parameter file (for ``node_name``, if given,
    merged as rcl does; otherwise every entry, which must not contradict each other)."""
    path = config_path(name_or_path)
    params = unflatten(load_param_file(path, node_name))
    if not params:
        raise ValueError(
            f"{path}: no ros__parameters" + (f" for {node_name!r}" if node_name else "")
        )
    return params


def flatten(params, prefix=""):
    """Nested dict -> {'a.b.c': value}, the ROS parameter names."""
    out = {}
    for k, v in params.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
        else:
            out[name] = v
    return out


def unflatten(flat):
    """{'a.b.c': value} -> nested dict (inverse of ``flatten``)."""
    out = {}
    for name, v in flat.items():
        node = out
        *head, last = name.split(".")
        for h in head:
            node = node.setdefault(h, {})
        node[last] = v
    return out


def apply_overrides(params, assignments):
    """A copy of the nested ``params`` with ``key.sub=value`` assignments applied (values
    read as YAML, as ``ros2 param set`` does); a key must already exist."""
    flat = flatten(params)
    for a in assignments:
        name, sep, text = a.partition("=")
        if not sep or not name:
            raise ValueError(f"--set: expected KEY=VALUE, got {a!r}")
        if name not in flat:
            raise ValueError(f"--set: unknown parameter {name!r}")
        flat[name] = yaml.load(text, Loader=_RosYamlLoader)
    return unflatten(flat)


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


def _node_pattern(key: str) -> re.Pattern:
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
        tree = yaml.load(f, Loader=_RosYamlLoader)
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
            if _node_pattern(key).match(fqn):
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
