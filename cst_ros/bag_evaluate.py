"""`cst-ros bag evaluate FILE`: a recorded run checked and evaluated offline, no ROS graph.

From the bag's task descriptions, experiment parameters and recorded transitions it
rebuilds chi, pi1*, pi_tr and both target FVI arms with the core library, compares them
with the models recorded in the bag (chi's training set, every Psi, pi_tr's pairs),
evaluates the recorded policies on fresh roll-outs and prints the TL vs no-TL table.
It also checks that the recording is complete (``cst-ros bag check``: the recorder's
loss count, sent == recorded per topic). Exit code 0 if everything matches within
``--tolerance`` and the recording is proven complete; 1 on a mismatch, a recorded output
missing or an incomplete recording (unless ``--allow-loss``), and after one line
``cst-ros bag evaluate: error: ...`` when the bag lacks an input (docs/cli.md); 2 for a
wrong command line.
"""

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from cst_ros.cli import CommandError, command, one_line, positive_count
from cst_ros.core.config import ExperimentConfig
from cst_ros.core.evaluation import METRIC_LABEL, evaluate_policy
from cst_ros.core.experiment import (
    Setup,
    add_near_optimal,
    check_transfer,
    evaluate_source,
    fit_chi,
    learn_model,
    learn_pi_tr,
    learn_source_policy,
    random_prior,
    run_arm,
    stream,
    uniform_samples,
)
from cst_ros.core.features import Features
from cst_ros.core.policies import GreedyPolicy
from cst_ros.core.task_description import ROLES
from cst_ros.core.tasks import is_module_kind, kind_allowed, make_system
from cst_ros.launch.graph import GRAPH, RESULTS
from cst_ros.nodes.common import TransitionBuffer
from cst_ros.plotting import pyplot
from cst_ros.ros import messages as wire
from cst_ros.ros.messages import MAX_FIRST_ROW

# the topics as `cst-ros launch` names them (the wire protocol's names in GRAPH)
EXPERIMENT = wire.EXPERIMENT.name
DESCRIPTIONS = {r: wire.resolve(wire.TASK_DESCRIPTION.name, f"/{r}", "") for r in ROLES}
TRANSITIONS = {r: wire.resolve(wire.TRANSITIONS.name, f"/{r}", "") for r in ROLES}
PSI = {
    params["mode"]: wire.resolve(wire.PSI.name, ns, name)
    for _, module, ns, name, params in GRAPH
    if module == "fvi_node"
}
(CHI,) = wire.launched_names(wire.CHI, GRAPH)
(PI_TR,) = wire.launched_names(wire.PI_TR, GRAPH)
_FRESH_EVAL_STAGE = 1000  # a stream no training stage uses: roll-outs the run never saw


class MissingData(Exception):
    """The bag lacks a topic the evaluation needs."""


def why(exc: BaseException) -> str:
    """Why a bag cannot be used, in one line (a MissingData says it in its own words)."""
    return " ".join(str(exc).split()) if isinstance(exc, MissingData) else one_line(exc)


def read_run(
    path: str | os.PathLike, transitions: bool = True
) -> tuple[dict[str, Any], dict[str, TransitionBuffer]]:
    """The messages of a run that the evaluation uses, decoded, and per role every
    recorded transition batch (in a TransitionBuffer; none read if not ``transitions``)."""
    from rclpy.serialization import deserialize_message

    from cst_ros.bag.reader import iter_raw

    wanted = {
        EXPERIMENT: wire.EXPERIMENT,
        CHI: wire.CHI,
        PI_TR: wire.PI_TR,
        **{t: wire.TASK_DESCRIPTION for t in DESCRIPTIONS.values()},
        **({t: wire.TRANSITIONS for t in TRANSITIONS.values()} if transitions else {}),
        **{t: wire.PSI for t in PSI.values()},
        **{t: wire.RESULT for t in RESULTS.values()},
    }
    # every recorded row is kept: the run's n is known only from the experiment message
    latest, batches = {}, {r: TransitionBuffer(r, MAX_FIRST_ROW) for r in TRANSITIONS}
    for m in iter_raw(path, topics=list(wanted)):
        msg = deserialize_message(m.data, wanted[m.topic].msg_type)
        role = next((r for r, t in TRANSITIONS.items() if t == m.topic), None)
        if role is None:
            latest[m.topic] = msg
            continue
        rows, first = wire.decode_transitions(msg, validate=False)  # the rows as recorded
        batches[role].add(rows, first)
    return latest, batches


def _psi(msg):
    return wire.decode_psi(msg, validate=False)[1]


def check_kinds(kinds: Mapping[str, object], allow: Sequence[str]) -> None:
    """Refuse a recorded system kind that would import a module the user did not name:
    a bag is data, and a node never imports a module because a message named it.
    ``kinds``: {where: kind}; ``allow``: the ``package.module:Class`` kinds allowed."""
    for where, kind in kinds.items():
        problem = kind_allowed(kind, allow)
        if problem:
            hint = ""
            if is_module_kind(kind):
                hint = f"; pass --allow-kind {kind} (only for a bag you trust)"
            raise ValueError(f"{where}: {problem}{hint}")


def build_setup(
    latest: Mapping[str, Any], params_file: str | None = None, allow: Sequence[str] = ()
) -> Setup:
    """Setup with local systems rebuilt from the recorded task descriptions.

    ``allow``: the ``package.module:Class`` kinds that may be imported (``--allow-kind``);
    those of ``params_file``, the user's own file, may be too."""
    allow = tuple(allow)
    if params_file:
        config = ExperimentConfig.from_yaml(params_file)
        allow += tuple(getattr(config, r).system["kind"] for r in ROLES)
    elif EXPERIMENT in latest:
        parameters = wire.decode_experiment(latest[EXPERIMENT])["parameters"]
        check_kinds(
            {f"{EXPERIMENT}: {k}": v for k, v in parameters.items() if k.endswith("system.kind")},
            allow,
        )
        config = ExperimentConfig.from_parameters(parameters)
    else:
        raise MissingData(
            f"no {EXPERIMENT} in the bag (record with `cst-ros launch`) and no --params FILE given"
        )
    desc = {}
    for role, topic in DESCRIPTIONS.items():
        if topic not in latest:
            raise MissingData(f"no {topic} in the bag")
        desc[role] = wire.decode_json_object(latest[topic], topic)
    check_kinds({f"{DESCRIPTIONS[r]}: kind": d.get("kind") for r, d in desc.items()}, allow)
    systems = {
        r: make_system(d["kind"], allow_modules=allow, **d["params"]) for r, d in desc.items()
    }
    run = {}
    for key in ("seed", "samples"):  # the run's own values, also with --params
        if key in desc["target"]:
            run[key] = desc["target"][key]
    for r, d in desc.items():  # the recorded run's own system, subspace and features win
        run[f"{r}.subspace"], run[f"{r}.features"] = d["subspace"], d["features"]
    config = config.with_values(run)
    config = dataclasses.replace(
        config,
        **{
            r: dataclasses.replace(getattr(config, r), system={"kind": d["kind"], **d["params"]})
            for r, d in desc.items()
        },
    )
    return Setup(
        config,
        systems["source"],
        systems["target"],
        systems["source"].space(desc["source"]["subspace"]),
        systems["target"].space(desc["target"]["subspace"]),
    ), desc


def _rows(batches, role, n, dim):
    """States, actions and successors of the first n recorded transitions of ``role``."""
    if not batches[role].batches:
        raise MissingData(f"no {TRANSITIONS[role]} in the bag")
    rows = batches[role].rows()
    if rows.shape[0] < n:
        raise MissingData(f"{TRANSITIONS[role]}: {rows.shape[0]} transitions recorded, {n} needed")
    return rows[:n, :dim], rows[:n, dim], rows[:n, dim + 1 :]


def recorded_models(latest: Mapping[str, Any]) -> dict[str, str]:
    """Per target arm, what its FVI node planned on (its result's ``model``; results of
    runs before that key, or none recorded: the simulator)."""
    out = {}
    for arm in ("transfer", "no_transfer", "uniform"):
        model = "simulator"
        if RESULTS[arm] in latest:
            try:
                model = wire.decode_json_object(latest[RESULTS[arm]], RESULTS[arm]).get(
                    "model", "simulator"
                )
            except ValueError as exc:
                model = exc
            if model not in ("simulator", "learned"):
                # said, then rebuilt as on the simulator: its Psi check shows the rest
                print(
                    f"warning: {RESULTS[arm]}: cannot tell what it planned on ({model}); "
                    f"rebuilt as planned on the simulator",
                    file=sys.stderr,
                )
                model = "simulator"
        out[arm] = model
    return out


def _diff(a, b):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float("inf") if a.shape != b.shape else float(np.max(np.abs(a - b), initial=0.0))


def evaluate(
    path: str | os.PathLike,
    params_file: str | None = None,
    tolerance: float = 1e-9,
    fresh_starts: int = 1000,
    model: str = "recorded",
    allow: Sequence[str] = (),
) -> dict[str, Any]:
    """Rebuild and compare; returns (report dict, list of mismatch strings).

    ``model``: what the rebuilt target arms plan on: ``recorded`` (each arm as its node
    did: the simulator's model, here the system of the recorded description, or a model
    learned from the recorded target transitions) or ``learned`` (every arm on the
    learned model: the target learned from the bag alone; an arm recorded on the
    simulator is then not compared, only evaluated).  ``allow``: the
    ``package.module:Class`` kinds the bag may name (they are imported)."""
    if model not in ("recorded", "learned"):
        raise ValueError(f"model: expected 'recorded' or 'learned', got {model!r}")
    t0 = time.perf_counter()
    latest, batches = read_run(path)
    setup, desc = build_setup(latest, params_file, allow)
    seed, n = setup.config.seed, setup.config.samples
    checks, mismatches = {}, []

    def check(name, recorded_topic, rebuilt, recorded_fn):
        if recorded_topic not in latest:
            checks[name] = None
            mismatches.append(f"{name}: {recorded_topic} not in the bag")
            return
        d = _diff(rebuilt, recorded_fn(latest[recorded_topic]))
        checks[name] = d
        if not d <= tolerance:
            mismatches.append(f"{name}: rebuilt and recorded differ by {d:.3g} > {tolerance:g}")

    S1, _, S1n = _rows(batches, "source", n, setup.source.state_dim)
    S2, A2, S2n = _rows(batches, "target", n, setup.target.state_dim)
    chi = fit_chi(setup, S1, S1n, S2, S2n, seed, source=desc["source"], target=desc["target"])
    check("chi training set", CHI, np.concatenate(chi.training_set(), axis=1), wire.chi_rows)
    src = learn_source_policy(setup, seed)
    check("pi1* Psi", PSI["source"], src.psi_, _psi)
    # pi_tr from the recorded pi1*, so a pi1* mismatch does not hide a pi_tr check
    psi_src = _psi(latest[PSI["source"]]) if PSI["source"] in latest else src.psi_
    pi1 = GreedyPolicy(
        setup.source,
        Features.for_system(desc["source"]["features"], setup.source),
        psi_src,
        setup.gamma("source"),
    )
    pi_tr = learn_pi_tr(setup, chi, pi1, n, seed)
    check(
        "pi_tr pairs",
        PI_TR,
        np.concatenate([pi_tr.states_, pi_tr.actions_[:, None]], axis=1),
        lambda m: wire.decode_pi_tr(m, validate=False),
    )
    eval_starts = setup.evaluation_starts(seed)
    recorded = recorded_models(latest)
    planned = {arm: "learned" if model == "learned" else m for arm, m in recorded.items()}
    learned = None
    if "learned" in planned.values():  # the target's dynamics from the bag's transitions
        learned = learn_model(setup, S2, A2, S2n)
    prior, guard = pi_tr, None
    if setup.config.guard.enabled:  # as fvi_transfer does: on what the arm plans on
        guard_model = learned if planned["transfer"] == "learned" else None
        guard = check_transfer(setup, pi_tr, n, seed, model=guard_model)
        prior = pi_tr if guard.accepted_ else random_prior(setup, n, seed)
    priors = {
        "transfer": (prior, None),
        "no_transfer": (random_prior(setup, n, seed), None),
        "uniform": (None, uniform_samples(setup, n, seed)),
    }
    arms = {
        arm: run_arm(
            setup,
            pr,
            n,
            seed,
            eval_starts,
            initial_samples=initial,
            model=learned if planned[arm] == "learned" else None,
        )
        for arm, (pr, initial) in priors.items()
    }
    for arm, row in arms.items():
        row["arm"] = arm
    add_near_optimal(list(arms.values()))  # rounds to near-optimal of the rebuilt runs
    not_compared = []
    for arm, row in arms.items():
        if planned[arm] != recorded[arm]:
            not_compared.append(f"{arm} Psi (recorded on the {recorded[arm]}, rebuilt learned)")
            continue
        check(f"{arm} Psi", PSI[arm], row["psi_alg4"], _psi)

    # the recorded policies on roll-outs from start states no stage of the run used
    fresh = setup.target.sample_start_states(stream(seed, n, _FRESH_EVAL_STAGE), fresh_starts)
    phi = Features.for_system(desc["target"]["features"], setup.target)
    horizon = setup.horizon(setup.target)

    def fresh_eval(psi):  # every policy on the same fresh starts and process noise
        pol = GreedyPolicy(setup.target, phi, psi, setup.config.gamma)
        noise = stream(seed, n, _FRESH_EVAL_STAGE + 1)
        return evaluate_policy(setup.target, pol, fresh, horizon, rng=noise)

    table = {}
    for arm in arms:
        if PSI[arm] in latest:
            ev = fresh_eval(_psi(latest[PSI[arm]]))
            table[arm] = {
                "final_reward": ev["final_reward"],
                "mean_reward": ev["mean_reward"],
                "return": ev["return"],
                "score": ev["score"],
                "model": recorded[arm],
                "alg4_iterations": arms[arm]["alg4_iterations"],
                "alg4_stop_reason": arms[arm]["alg4_stop_reason"],
                "alg4_rounds_to_near_optimal": arms[arm]["alg4_rounds_to_near_optimal"],
                "alg4_seconds_rebuilt": arms[arm]["alg4_seconds"],
            }
            if planned[arm] != recorded[arm]:  # the target learned from the bag alone
                table[arm]["learned_score"] = fresh_eval(arms[arm]["psi_alg4"])["score"]
    # a drive (--drive): the recorded closed loop against the library's roll-out; a late
    # command (the controller reports each) takes the trajectory off the library's, so then
    # the steps are checked one by one (bag_drive)
    from cst_ros.bag_drive import check_drives

    drives = check_drives(path, setup)
    for leg in drives:
        name = f"drive {leg['policy'].removeprefix('fvi:/target/')}"
        checks[name] = leg["state_difference"]
        if leg["reported_late"] == 0 and (
            not leg["state_difference"] <= tolerance or leg["commands_differ"]
        ):
            mismatches.append(
                f"{name}: recorded and library roll-out differ by "
                f"{leg['state_difference']:.3g}, {leg['commands_differ']} command(s) differ"
            )
        if (
            not leg["replay_difference"] <= tolerance
            or leg["unexplained"]
            or leg["late"] != leg["reported_late"]
        ):
            mismatches.append(
                f"{name}: the plant's steps differ by {leg['replay_difference']:.3g}; "
                f"{leg['unexplained']} command(s) neither the policy's nor the one before; "
                f"{leg['late']} late against {leg['reported_late']} the controller counted"
            )
    report = {
        "bag": str(path),
        "experiment": setup.name,
        "closed_loop": [
            {k: v for k, v in leg.items() if k not in ("states", "applied")} for leg in drives
        ],
        "seed": seed,
        "samples": n,
        "source_score": evaluate_source(setup, src, seed)["score"],
        "source_score_metric": setup.source.score_metric,
        "score_metric": setup.target.score_metric,
        "chi_matched_fraction": chi.matched_fraction_,
        "pi_tr_accepted_fraction": pi_tr.accepted_fraction_,
        "checks": checks,
        "not_compared": not_compared,
        "models": {"recorded": recorded, "rebuilt": planned},
        **({"model_diagnostics": learned.model.diagnostics()} if learned is not None else {}),
        **(guard.diagnostics() if guard is not None else {}),
        "fresh_evaluation": table,
        "fresh_starts": fresh_starts,
        "seconds": time.perf_counter() - t0,
    }
    return report, mismatches


def format_report(report: dict[str, Any], mismatches: Sequence[str], tolerance: float) -> str:
    lines = [
        f"{report['bag']}: {report['experiment']}, seed {report['seed']}, n = {report['samples']}",
        f"chi matched fraction {report['chi_matched_fraction']:.3f}, pi_tr accepted "
        f"fraction {report['pi_tr_accepted_fraction']:.3f}, pi1* "
        f"{METRIC_LABEL[report['source_score_metric']]} {report['source_score']:.3f}",
        "",
        f"{'rebuilt vs recorded':<22} | max |difference|",
    ]
    for name, d in report["checks"].items():
        state = "missing" if d is None else f"{d:.3g}  {'ok' if d <= tolerance else 'MISMATCH'}"
        lines.append(f"{name:<22} | {state}")
    for name in report.get("not_compared", ()):
        lines.append(f"{name}: not compared")
    if "guard_accepted" in report:
        lines.append(
            f"negative-transfer guard: {'accepted' if report['guard_accepted'] else 'refused'}"
            f" (score {report['guard_score']:+.4f}, threshold {report['guard_threshold']:+.4f})"
        )
    if "model_diagnostics" in report:
        rmse = report["model_diagnostics"].get("one_step_rmse")
        lines.append(
            f"target model learned from {report['model_diagnostics']['n_transitions']} "
            f"recorded transitions" + (f", one-step RMSE {rmse}" if rmse else "")
        )
    lines += [
        "",
        f"recorded policies on {report['fresh_starts']} fresh start states:",
        f"{'arm':<12} | {METRIC_LABEL[report['score_metric']]:>18} | {'per-step':>9} | "
        f"{'A4 rounds':>9} | "
        f"{'stop':<11} | rounds to near-optimal (rebuilt)",
    ]
    for arm, r in report["fresh_evaluation"].items():
        k = r.get("alg4_rounds_to_near_optimal")
        learned = r.get("learned_score")
        lines.append(
            f"{arm:<12} | {r['score']:>18.3f} | {r['mean_reward']:>9.3f} | "
            f"{r['alg4_iterations']:>9} | {r.get('alg4_stop_reason', '-'):<11} | "
            f"{'not reached' if k is None else k}"
            + ("" if learned is None else f" | learned from the bag: {learned:.3f}")
        )
    verdict = (
        "OK: every recorded model is reproduced"
        if not mismatches
        else "MISMATCH: " + "; ".join(mismatches)
    )
    lines.append(f"\n{verdict} ({report['seconds']:.1f} s)")
    return "\n".join(lines)


def plot(report: dict[str, Any], path: str | os.PathLike) -> None:
    plt = pyplot()
    arms = list(report["fresh_evaluation"])
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.bar(
        arms,
        [report["fresh_evaluation"][a]["score"] for a in arms],
        color=["tab:blue", "tab:gray"][: len(arms)],
    )
    ax.set_ylabel(f"{METRIC_LABEL[report['score_metric']]} (fresh roll-outs)")
    ax.set_title(f"{report['experiment']}, n = {report['samples']}, seed {report['seed']}")
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", help="a bag recorded by `cst-ros launch` (runs/<name>/<name>.mcap)")
    p.add_argument("--params", metavar="FILE", help="experiment parameters if the bag has none")
    p.add_argument(
        "--tolerance",
        type=float,
        default=1e-9,
        help="largest accepted |rebuilt - recorded| (default 1e-9)",
    )
    p.add_argument(
        "--fresh-starts",
        type=positive_count,
        default=1000,
        help="start states of the fresh evaluation roll-outs (default 1000)",
    )
    p.add_argument(
        "--model",
        choices=("recorded", "learned"),
        default="recorded",
        help="what the rebuilt target arms plan on: as each recorded node did (default), or "
        "a model learned from the bag's target transitions (the target learned from the "
        "bag alone; arms recorded on the simulator are then evaluated, not compared)",
    )
    p.add_argument(
        "--allow-kind",
        action="append",
        default=[],
        metavar="KIND",
        help="a package.module:Class system kind the bag may name and that may therefore be "
        "imported (repeatable; built-in, gymnasium and installed entry-point kinds always "
        "may; only for a bag you trust)",
    )
    p.add_argument("--json", metavar="PATH", help="write the report as JSON")
    p.add_argument("--plot", metavar="PATH.png", help="bar chart of the fresh evaluation")
    p.add_argument(
        "--allow-loss",
        action="store_true",
        help="do not fail when the bag is not proven complete (messages lost, "
        "recorder killed, sent != recorded; see `cst-ros bag check`)",
    )


def run(args: argparse.Namespace, _ros_args: Sequence[str] = ()) -> int:
    """Evaluate and print; the exit code (docs/bags.md).  A bag that lacks what is needed
    raises CommandError (one line, exit code 1); BagError (unreadable file) is left to the
    bag CLI's handler."""
    from cst_ros.bag.reader import BagError

    try:
        report, mismatches = evaluate(
            args.bag,
            args.params,
            args.tolerance,
            args.fresh_starts,
            args.model,
            allow=getattr(args, "allow_kind", ()),
        )
    except BagError:
        raise
    except (MissingData, ValueError, KeyError) as exc:
        raise CommandError(f"{args.bag}: cannot evaluate: {why(exc)}") from None
    from cst_ros.bag.counts import check, summary_line

    completeness = check(args.bag)
    report["recording"] = {
        "complete": not completeness["problems"],
        "lost": completeness["lost"],
        "problems": completeness["problems"],
    }
    print(format_report(report, mismatches, args.tolerance))
    loss = bool(completeness["problems"])
    print(
        f"recording: {summary_line(completeness)}"
        + ("  (accepted: --allow-loss)" if loss and args.allow_loss else "")
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({**report, "mismatches": mismatches}, f, indent=1)
    if args.plot:
        plot(report, args.plot)
    # a recorded output missing is a failed check too (its line reads 'missing')
    missing = any(d is None for d in report["checks"].values())
    return 1 if mismatches or missing or (loss and not args.allow_loss) else 0


@command("cst-ros bag evaluate")
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="cst-ros bag evaluate",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(p)
    return run(p.parse_args(sys.argv[1:] if argv is None else argv))
