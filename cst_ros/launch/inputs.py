"""What `cst-ros launch` refuses before it starts a process, each as one line: the
experiment file, --samples/--seed, the domain, and a run too large for this machine's
memory or disk. The experiment file is read here, once, into the run's ExperimentConfig."""

from __future__ import annotations

import argparse
import os
import re

from cst_ros.core.config import (
    ExperimentConfig,
    did_you_mean,
    flatten,
    load_parameters,
    samples_problem,
)
from cst_ros.launch.errors import LaunchError
from cst_ros.launch.graph import GRAPH_ARMS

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
    except ValueError as exc:
        raise LaunchError(_file_problem(args, str(exc), own)) from None
    for flag, name, value in (
        ("--samples", "samples", args.samples),
        ("--seed", "seed", args.seed),
    ):
        if value is not None:
            try:
                config = config.with_values({name: value})
            except ValueError as exc:
                raise LaunchError(f"{flag} {value}: {exc}") from None
    # the sample limit (the target task's and this machine's memory) first: a run that
    # cannot fit fails wherever it records (and the disk's free space is what changes
    # from machine to machine)
    problem = samples_problem(config, len(GRAPH_ARMS), "the three target FVI nodes")
    if problem is None and not args.no_record:
        problem = disk_problem(config.samples)
    if problem:
        raise LaunchError(problem)
    return config


def _file_problem(args: argparse.Namespace, text: str, own: set[str]) -> str:
    """The experiment file's error as one line naming the file, with a did-you-mean."""
    if "unknown parameter" in text and "did you mean" not in text:
        unknown = re.findall(r"'([\w.]+)'", text.split(";")[0])
        known = list(ExperimentConfig().to_parameters()) + sorted(own)
        text += did_you_mean(unknown, known)
    return f"{args.params_file}: {text}" if args.params_file not in text else text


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
