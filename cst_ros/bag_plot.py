"""``cst-ros bag plot BAG [--out DIR]``: pictures of a recorded run.

* ``drive.png``: the closed-loop drive (``cst-ros launch --drive``), every state variable,
  the per-step reward and the command the plant applied against time, one column per leg
  (pi_tr, then the final policy, from the same start), as recorded on
  ``/target/joint_states``; the goal region (where the reward is near its best) shaded on
  the variables that bound it, the best reward level dashed, each leg's return and its
  bounds in the title;
* ``monitor.png``: every target arm's monitor reward per round of Algorithm 4 (from the
  recorded results);
* ``transfer.png``: chi's matched fraction and pi_tr's accepted fraction.

A picture whose data the bag lacks is skipped with one line.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from cst_ros import bag_evaluate
from cst_ros.bag_drive import leg_trajectory, read_drives
from cst_ros.cli import CommandError
from cst_ros.core.closed_loop import goal_region
from cst_ros.core.evaluation import step_rewards
from cst_ros.launch.graph import DIAGNOSTICS, RESULTS
from cst_ros.plotting import pyplot
from cst_ros.ros import messages as wire

ARM_COLORS = {"transfer": "tab:blue", "no_transfer": "tab:gray", "uniform": "tab:orange"}


def _diagnostics(path) -> dict[str, dict[str, str]]:
    from rclpy.serialization import deserialize_message

    from cst_ros.bag.reader import iter_raw

    out = {}
    topics = {t: k for k, t in DIAGNOSTICS.items()}
    for m in iter_raw(path, topics=list(topics)):
        values = wire.decode_diagnostics(
            deserialize_message(m.data, wire.CHI_DIAGNOSTICS.msg_type)
        )
        if values is not None:
            out[topics[m.topic]] = values
    return out


def _save(plt, fig, out_dir, name) -> str:
    fig.tight_layout()
    file = os.path.join(out_dir, f"{name}.png")
    fig.savefig(file, dpi=90)
    plt.close(fig)
    return file


def _plot_drive(plt, setup, path, out_dir) -> str | None:
    drive, joint_states, _ = read_drives(path)
    if drive is None or not drive.get("legs"):
        return None
    T = setup.target
    legs = drive["legs"]
    rows = T.state_dim + 2
    fig, axes = plt.subplots(
        rows, len(legs), figsize=(4.2 * len(legs), 1.45 * rows + 0.8), sharex="col",
        sharey="row", squeeze=False,
    )  # fmt: skip
    units = list(getattr(T, "state_units", ())) or [""] * T.state_dim
    best, worst, bands = goal_region(T, np.random.default_rng(0))
    for j, leg in enumerate(legs):
        states, applied = leg_trajectory(T, leg, joint_states)
        t = np.arange(states.shape[0]) * T.dt
        for i, name in enumerate(T.state_names):
            ax = axes[i, j]
            if name in bands:  # the goal region's projection on this variable
                ax.axhspan(*bands[name], color="tab:green", alpha=0.18, lw=0)
            ax.plot(t, states[:, i], color="tab:blue", lw=1.4)
            ax.set_ylabel(f"{name} [{units[i]}]" if units[i] else name)
            ax.grid(alpha=0.3)
        ax = axes[-2, j]
        rewards = step_rewards(T, states[:, None, :], applied[:, None])[:, 0]
        ax.axhline(best, color="tab:green", ls="--", lw=1.0, label=f"best {best:.3g}")
        ax.step(t[1:], rewards, where="pre", color="tab:purple", lw=1.2)
        ax.set_ylabel("reward")
        ax.legend(loc="lower right", fontsize=7)
        ax.grid(alpha=0.3)
        ax = axes[-1, j]
        ax.step(t[1:], applied, where="pre", color="tab:red", lw=1.2)
        pad = 0.1 * (T.actions.max() - T.actions.min() or 1.0)
        ax.set_ylim(T.actions.min() - pad, T.actions.max() + pad)  # the whole action set
        ax.set_ylabel(f"{T.action_name} [{T.action_unit}]")
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
        bounds = f" of [{worst * leg['steps']:.3g}, {best * leg['steps']:.3g}]"
        end = f", episode {leg['episode_end']}" if leg.get("episode_end") else ""
        axes[0, j].set_title(
            f"{leg['policy'].removeprefix('fvi:/target/')}: return {leg['return']:.3g}"
            f"{bounds if best > worst else ''}\n{leg['steps']} steps{end}, final reward "
            f"{leg['final_reward']:.3g}",
            fontsize=9,
        )
    fig.suptitle(
        f"{setup.name}: closed loop on the live target, every leg from the same start\n"
        f"green: where the reward is within 5 % of its best",
        fontsize=10,
    )
    return _save(plt, fig, out_dir, "drive")


def _plot_monitor(plt, setup, latest, out_dir) -> str | None:
    curves = {}
    for mode, topic in RESULTS.items():
        msg = latest.get(topic)
        if msg is None or mode == "source":
            continue
        result = wire.decode_json_object(msg, topic)
        if "alg4_monitor_rewards" in result:
            curves[mode] = result["alg4_monitor_rewards"]
    if not curves:
        return None
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for mode, r in curves.items():
        ax.plot(range(1, len(r) + 1), r, marker="o", label=mode, color=ARM_COLORS.get(mode))
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("round of Algorithm 4")
    ax.set_ylabel("monitor reward")
    ax.set_title(f"{setup.name}: target arms", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(plt, fig, out_dir, "monitor")


def _plot_transfer(plt, setup, path, out_dir) -> str | None:
    diag = _diagnostics(path)
    values = {
        "chi matched": diag.get("chi", {}).get("matched_fraction"),
        "pi_tr accepted": diag.get("pi_tr", {}).get("accepted_fraction"),
    }
    values = {k: float(v) for k, v in values.items() if v is not None}
    if not values:
        return None
    fig, ax = plt.subplots(figsize=(3.6, 3.0))
    ax.bar(list(values), list(values.values()), color=["tab:green", "tab:purple"][: len(values)])
    for i, v in enumerate(values.values()):
        ax.text(i, v + 0.02, f"{v:.3f}", ha="center", fontsize=9)
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("fraction")
    ax.set_title(f"{setup.name}: Algorithms 2 and 3", fontsize=10)
    return _save(plt, fig, out_dir, "transfer")


def plot_bag(
    path: str | os.PathLike,
    out_dir: str | os.PathLike,
    allow: Sequence[str] = (),
    params_file: str | None = None,
) -> dict[str, Any]:
    """Write the pictures; {picture: file or None (no data)}.  ``params_file``: the run's
    experiment file, as for ``bag evaluate --params`` (its own kinds are allowed)."""
    plt = pyplot()
    latest, _ = bag_evaluate.read_run(path)
    setup, _ = bag_evaluate.build_setup(latest, params_file, allow)
    os.makedirs(out_dir, exist_ok=True)
    return {
        "drive": _plot_drive(plt, setup, path, out_dir),
        "monitor": _plot_monitor(plt, setup, latest, out_dir),
        "transfer": _plot_transfer(plt, setup, path, out_dir),
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", help="a bag recorded by `cst-ros launch` (runs/<name>/<name>.mcap)")
    p.add_argument("--out", metavar="DIR", help="where the PNGs go (default: the bag's folder)")
    p.add_argument(
        "--allow-kind",
        action="append",
        default=[],
        metavar="KIND",
        help="a package.module:Class system kind the bag may name (imported; a bag you trust)",
    )
    p.add_argument(
        "--params",
        metavar="FILE",
        help="the run's experiment file: the kinds it names are allowed (as bag evaluate's)",
    )


def run(args: argparse.Namespace, _ros_args: Sequence[str] = ()) -> int:
    out = args.out or os.path.dirname(os.path.abspath(args.bag))
    try:
        files = plot_bag(args.bag, out, args.allow_kind, args.params)
    except (bag_evaluate.MissingData, ValueError, KeyError) as exc:
        raise CommandError(f"{args.bag}: cannot plot: {bag_evaluate.why(exc)}") from None
    for name, file in files.items():
        print(f"{name}: {file}" if file else f"{name}: no data in the bag, skipped")
    return 0


__all__ = ["add_arguments", "plot_bag", "run"]
