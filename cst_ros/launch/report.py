"""What a launch prints and writes after the run: the result table with the near-optimal
fields and speed-ups, the closed-loop line, the ``--json`` file, the bag's check and
pictures."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from cst_ros.launch.errors import one_line
from cst_ros.launch.graph import GRAPH_ARMS

if TYPE_CHECKING:
    from cst_ros.core.config import ExperimentConfig
    from cst_ros.launch.monitor import Monitor


def arm_rows(results: dict, diagnostics: dict) -> list[dict]:
    """The target arms' results as core-library rows, with the near-optimal fields
    (``experiment.add_near_optimal``); the transfer arm's ``pi_tr_seconds`` are the
    mapper's and transfer node's fit seconds, as in ``cst-ros table1``."""
    # here, not at the top: core.experiment imports scipy, 0.4 s a refused launch need not pay
    from cst_ros.core.experiment import add_near_optimal

    pi_tr_seconds = sum(
        float(diagnostics.get(k, {}).get("fit_seconds", 0.0)) for k in ("chi", "pi_tr")
    )
    rows = [
        {
            **results[arm],
            "arm": arm,
            "experiment": "graph",
            "seed": 0,
            "samples": 0,
            "pi_tr_seconds": pi_tr_seconds,
        }
        for arm in GRAPH_ARMS
        if arm in results
    ]
    return add_near_optimal(rows) if len(rows) == len(GRAPH_ARMS) else rows


def format_results(results: dict, diagnostics: dict, experiment: str, n: int, seed: int) -> str:
    """The result table of a run (the source, chi and pi_tr, one row per arm, speed-ups)."""
    from cst_ros.core.experiment import speedups

    src = results.get("source", {})
    lines = [
        f"\n{experiment}: seed {seed}, n = {n} target samples",
        f"pi1* (source FVI): {src.get('source_score_metric', 'final_reward').replace('_', ' ')} "
        f"{src.get('source_score', src.get('source_final_reward', float('nan'))):.3f}, "
        f"{src.get('source_iterations', '-')} outer iterations, "
        f"{src.get('source_seconds', float('nan')):.2f} s",
        f"chi: matched fraction {diagnostics.get('chi', {}).get('matched_fraction', '-')}; "
        f"pi_tr: accepted fraction {diagnostics.get('pi_tr', {}).get('accepted_fraction', '-')}",
        f"{'arm':<12} | {'reward A1':>10} | {'reward A4':>10} | {'per-step A1':>11} | "
        f"{'A4 rounds':>9} | {'stop':<11} | {'A4 s':>7} | {'rounds→near':>11} | {'s→near':>7}",
    ]
    rows = arm_rows(results, diagnostics)
    if any(r.get("model") == "learned" for r in rows):
        lines.insert(3, "target FVI planned on a model learned from /target/transitions")
    guard = results.get("transfer", {})
    if "guard_accepted" in guard:
        verdict = "accepted" if guard["guard_accepted"] else "refused (random prior)"
        lines.insert(3, f"negative-transfer guard: {verdict}, score {guard['guard_score']:+.4f}")

    def num(r, key, fmt):
        v = r.get(key)
        return "-" if v is None else fmt.format(v)

    metric = next((r["score_metric"] for r in rows if "score_metric" in r), "final_reward")
    if metric != "final_reward":
        lines.insert(3, f"reward = the target's {metric.replace('_', ' ')}")
    for r in rows:
        lines.append(
            f"{r['arm']:<12} | {r.get('fixed_' + metric, float('nan')):>10.3f} | "
            f"{r.get('alg4_' + metric, float('nan')):>10.3f} | "
            f"{r.get('fixed_mean_reward', float('nan')):>11.3f} | "
            f"{r.get('alg4_iterations', '-'):>9} | {r.get('alg4_stop_reason', '-'):<11} | "
            f"{num(r, 'alg4_total_seconds', '{:.2f}'):>7} | "
            f"{num(r, 'alg4_rounds_to_near_optimal', '{}'):>11} | "
            f"{num(r, 'alg4_seconds_to_near_optimal', '{:.2f}'):>7}"
        )
    if len(rows) == len(GRAPH_ARMS):
        lines.append(
            f"near-optimal: monitor reward >= 0.95 x {rows[0]['near_optimal_reference']:.3f}"
            f" (the best any arm reached); transfer seconds include chi and pi_tr"
        )
        for sp in speedups(rows):
            value = "not reached by both" if sp["geomean"] is None else f"{sp['geomean']:.2f}x"
            lines.append(
                f"speed-up vs {sp['baseline']:<11} in {sp['metric']:<7}: {value} "
                f"(one seed; `cst-ros speedup` gives the CI over seeds)"
            )
    return "\n".join(lines)


def closed_loop_line(drive: dict) -> str:
    """The launch's one line on the drive: the final policy's leg, then pi_tr's, then the
    states and actions the controller refused, by reason."""

    def leg(d):
        late = d.get("applied_late", 0) + d.get("not_commanded", 0)
        end = f", episode {d['episode_end']}" if d.get("episode_end") else ""
        return (
            f"{d['steps']} steps ({d['seconds']:g} s{end}) with {d['policy']} from "
            f"{[round(x, 3) for x in d['start']]}: return {d['return']:.4g}, final-state "
            f"reward {d['final_reward']:.4g}"
            + (f", {late} step(s) not under the policy's command" if late else "")
        )

    others = [d for d in drive.get("legs", [])[:-1]]
    refused = drive.get("refused_total", {})
    parts = [f"{r} {n}" for r, n in refused.items() if n]
    return (
        f"closed loop: {leg(drive)}; latency p50 {drive['latency_p50_ms']:.2f} ms, p99 "
        f"{drive['latency_p99_ms']:.2f} ms, {drive['misses']} missed period(s)"
        + "".join(f"; before it {leg(d)}" for d in others)
        + f"; refused {sum(refused.values())}"
        + (f" ({', '.join(parts)})" if parts else "")
    )


def write_json(
    target: str, monitor: Monitor, experiment: str, n: int, seed: int, run_id: str
) -> bool:
    """Write the run's results (``monitor``'s) to ``target`` (--json); False (and one line)
    if it cannot be."""
    results, diagnostics = monitor.results, monitor.diagnostics
    doc = {
        "experiment": experiment,
        "samples": n,
        "seed": seed,
        "run_id": run_id,
        "results": results,
        "arms": arm_rows(results, diagnostics),
        "diagnostics": diagnostics,
    }
    if monitor.drive is not None:
        doc["closed_loop"] = monitor.drive
    path = os.path.abspath(target)
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        text = json.dumps(doc, indent=1)
        with open(path + ".partial", "w") as f:
            f.write(text)
        os.replace(path + ".partial", path)
        return True
    except OSError as exc:
        from contextlib import suppress

        from cst_ros.bag.writer import disk_text

        with suppress(OSError):
            os.unlink(path + ".partial")
        print(
            f"cst-ros launch: error: could not write {target}: {exc.strerror} ({disk_text(path)})",
            file=sys.stderr,
        )
        return False


def check_bag(bag: str, run_id: str, allow_loss: bool) -> bool:
    """Print what the bag proves; returns False if it is not proven complete."""
    from cst_ros.bag.counts import check, summary_line
    from cst_ros.bag.reader import BagError, recover

    try:
        result = check(bag, run_id=run_id)
    except BagError as exc:
        print(f"cst-ros launch: bag: {exc}", file=sys.stderr)
        return False
    if result["truncated"]:
        fixed = bag[: -len(".mcap")] + ".recovered.mcap"
        try:
            report = recover(bag, fixed, overwrite=True)
            print(
                f"cst-ros launch: bag {bag} was cut; recovered {report['messages']} messages "
                f"into {fixed}",
                file=sys.stderr,
            )
        except BagError as exc:
            print(
                f"cst-ros launch: bag {bag} was cut and cannot be recovered: {exc}",
                file=sys.stderr,
            )
        except OSError as exc:  # a full disk: the cut bag stays, for `bag recover` elsewhere
            from cst_ros.bag.writer import disk_text

            print(
                f"cst-ros launch: bag {bag} was cut and cannot be recovered next to it: "
                f"{exc.strerror} ({disk_text(bag)}); `cst-ros bag recover` it elsewhere",
                file=sys.stderr,
            )
    line = (
        f"bag check: {summary_line(result)}  (details: cst-ros bag check {os.path.relpath(bag)})"
    )
    print(line, file=sys.stdout if not result["problems"] else sys.stderr, flush=True)
    return not result["problems"] or allow_loss


def own_kinds(config: ExperimentConfig) -> tuple[str, ...]:
    """The ``package.module:Class`` kinds of the run's own experiment: they may be imported
    to read the run's bag (built-in, gymnasium and entry-point kinds always may)."""
    from cst_ros.core.tasks import is_module_kind

    kinds = (config.source.system["kind"], config.target.system["kind"])
    return tuple(k for k in dict.fromkeys(kinds) if is_module_kind(k))


def plot(bag: str, allow: Sequence[str] = ()) -> None:
    """The bag's pictures next to it, one line each; a failure is a line, not the run's.
    ``allow``: the ``package.module:Class`` kinds the bag may name (``own_kinds``)."""
    try:
        from cst_ros.bag_plot import plot_bag

        files = plot_bag(bag, os.path.dirname(bag), allow=allow)
    except (SystemExit, Exception) as exc:  # noqa: BLE001 - the run is done and recorded
        print(f"cst-ros launch: could not draw {bag}: {one_line(exc)}", file=sys.stderr)
        return
    drawn = [os.path.relpath(f) for f in files.values() if f]
    print(f"pictures: {', '.join(drawn)}")
