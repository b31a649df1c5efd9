"""Experiment configuration: the ROS 2 parameter files in ``config/`` read without ROS.

A file holds ``/**:`` (or a node name) -> ``ros__parameters:`` -> nested keys.  Nested
keys are what ROS turns into dotted parameter names; ``flatten`` gives that view.
"""
import os
import sys

import yaml

EXPERIMENTS = ("mass_spring", "pendulum_cartpole")


def config_dir():
    """The installed ``share/cst_ros/config`` or, from a source checkout, ``config/``."""
    candidates = [os.path.join(sys.prefix, "share", "cst_ros", "config"),
                  os.path.join(os.path.dirname(__file__), "..", "..", "config")]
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


def load_parameters(name_or_path, node_name="/**"):
    """The nested ``ros__parameters`` dict of a parameter file (``/**`` merged under the node's)."""
    path = config_path(name_or_path)
    with open(path) as f:
        doc = yaml.safe_load(f)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a mapping of node names to ros__parameters")
    out = {}
    for key in ("/**", node_name):
        section = doc.get(key) or {}
        params = section.get("ros__parameters") if isinstance(section, dict) else None
        if params is None and key in doc:
            raise ValueError(f"{path}: section {key!r} has no ros__parameters")
        _merge(out, params or {})
    if not out:
        raise ValueError(f"{path}: no ros__parameters for '/**' or {node_name!r}")
    return out


def _merge(dst, src):
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _merge(dst[k], v)
        else:
            dst[k] = v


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
