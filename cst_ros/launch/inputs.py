"""What `cst-ros launch` refuses before it starts a process, each as one line: the
experiment file, --samples/--seed, the domain, and a run too large for this machine's
memory or disk. The experiment file is read here, once, into the run's ExperimentConfig."""

from __future__ import annotations

import argparse
import os
import re

from cst_ros.core.config import ExperimentConfig, did_you_mean, flatten, load_parameters
from cst_ros.launch.errors import LaunchError

MAX_DOMAIN_ID = 232  # Fast DDS's ports (7400 + 250 d + ...) must stay below 65536


def domain_problem(value: str | int, source: str) -> str | None:
    """Why ``value`` (of ``source``) is not a ROS domain id, or None."""
    if isinstance(value, str):
        try:
            value = int(value.strip(), 10)
        except ValueError:
            return (
                f"{source}={value!r}: expected an integer in [0, {MAX_DOMAIN_ID}] "
                f"(unset ROS_DOMAIN_ID for a free one)"
            )
    if not 0 <= value <= MAX_DOMAIN_ID:
        return (
            f"{source}={value}: expected an integer in [0, {MAX_DOMAIN_ID}] (the DDS ports "
            f"of a larger one do not exist; a negative one would be domain 0, shared)"
        )
    return None


def memory_problem(config: ExperimentConfig) -> str | None:
    """A sample count whose Algorithm 4 cannot fit in this machine's available memory:
    a lower bound, the three target FVI nodes' sample sets with their successors and
    features (float64) in the rounds that must run (two when samples accumulate)."""
    from cst_ros.core.features import Features
    from cst_ros.core.tasks import make_system

    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            info = dict(line.split(":", 1) for line in f)
        available = int(info["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return None  # not Linux: not checked
    target = make_system(**config.target.system)
    p = Features.for_system(config.target.features, target).n_features
    A, d, n = target.n_actions, target.state_dim, config.samples
    rounds = 2 if config.fvi.sample_handling == "accumulate" else 1
    need = 3 * 8 * rounds * n * (A + 1) * (p + d)
    if need <= available:
        return None
    return (
        f"samples={n}: the three target FVI nodes need at least {need / 2**30:.1f} GiB "
        f"({rounds} round(s) of n x (|A2| + 1) = {A + 1} states and their {p} features, "
        f"float64, each), more than the {available / 2**30:.1f} GiB available here"
    )


# The bag's size, estimated from the default run (mass_spring, n = 1000: 7.6 MB) with a
# margin: a fixed part (descriptions, the source task, the models) and one per sample
BAG_BASE_BYTES, BAG_BYTES_PER_SAMPLE = 5_000_000, 8_000


def disk_problem(samples: int) -> str | None:
    """A disk too small for the run's bag under runs/, or None."""
    from cst_ros.bag.writer import disk_of, disk_text

    need = BAG_BASE_BYTES + BAG_BYTES_PER_SAMPLE * samples
    _, free, _ = disk_of("runs")
    if free >= need:
        return None
    return (
        f"runs/: the bag needs about {need / 1e6:.0f} MB (estimate: 5 MB + 8 kB per sample, "
        f"n = {samples}), {disk_text('runs')}; free space, run elsewhere or --no-record"
    )


def check_inputs(args: argparse.Namespace) -> ExperimentConfig:
    """The run's experiment: the file with --samples/--seed, read and checked once.

    Raises LaunchError with the reason as one line for what `cst-ros launch` refuses
    before it starts a process: the experiment file (YAML, its structure, unknown keys,
    every value, the kinds), --samples/--seed, the domain ($ROS_DOMAIN_ID; argparse checks
    --domain-id), a sample count too large for this machine's memory and a bag too large
    for its disk."""
    env_domain = os.environ.get("ROS_DOMAIN_ID")
    if env_domain:
        problem = domain_problem(env_domain, "ROS_DOMAIN_ID")
        if problem:
            raise LaunchError(problem)
    own: set[str] = set()
    try:
        flat = flatten(load_parameters(args.params_file))
        try:
            config = ExperimentConfig.from_parameters(flat)
        except ValueError as exc:
            if "unknown parameter" not in str(exc):
                raise
            # a node's own option in the file (imports the nodes, rclpy: only then)
            from cst_ros.nodes.common import node_option_names

            own = node_option_names()
            config = ExperimentConfig.from_parameters(
                {k: v for k, v in flat.items() if k not in own}
            )
        overrides = {"samples": args.samples} if args.samples else {}
        if args.seed is not None:
            overrides["seed"] = args.seed
        config = config.with_values(overrides)
        # memory first: a run that cannot fit fails wherever it records (and the disk's
        # free space is what changes from machine to machine)
        problem = memory_problem(config)
        if problem is None and not args.no_record:
            problem = disk_problem(config.samples)
        if problem:
            raise LaunchError(problem)
    except ValueError as exc:
        text = str(exc)
        if "unknown parameter" in text and "did you mean" not in text:
            unknown = re.findall(r"'([\w.]+)'", text.split(";")[0])
            known = list(ExperimentConfig().to_parameters()) + sorted(own)
            text += did_you_mean(unknown, known)
        raise LaunchError(
            f"{args.params_file}: {text}" if args.params_file not in text else text
        ) from None
    return config


def check_domain(args: argparse.Namespace, env_domain: int | None) -> str | None:
    """Refuse a domain that already has participants on this host (unless --share-domain)."""
    from cst_ros.ros.supervisor import domain_in_use

    chosen = args.domain_id if args.domain_id is not None else env_domain
    if chosen is None or args.share_domain or not domain_in_use(chosen):
        return None
    source = "--domain-id" if args.domain_id is not None else "$ROS_DOMAIN_ID"
    return (
        f"ROS_DOMAIN_ID {chosen} ({source}) already has participants on this host "
        f"(another launch or ROS tool?); choose another --domain-id, unset ROS_DOMAIN_ID "
        f"for a free one, or pass --share-domain"
    )
