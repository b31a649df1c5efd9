"""`cst-ros policy export / show`: a learned policy of a recorded run as a policy file.

``export BAG --out FILE [--policy pi_tr | fvi:<node> | best]`` writes one policy of a run
recorded by ``cst-ros launch`` from the bag alone: pi_tr from ``/pi_tr``'s pairs, the greedy
policy of an FVI node's ``<node>/psi``, or ``best``, the policy the controller's ``best``
acts with once every candidate has a result (pi_tr, replaced by the FVI policy whose
recorded result scores highest).  ``show FILE`` says what a file is, for which task, its
score and where it came from.  The format: docs/output-formats.md; driving from a file:
``controller_node policy:=file:FILE`` (docs/controller.md).

Errors are one line ``cst-ros policy <sub>: error: ...`` on stderr with exit code 1 (a bag
without that policy, a truncated bag, a module kind not allowed, a bad file); a wrong
command line exits 2, Ctrl-C 130.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
from collections.abc import Sequence
from importlib import metadata

from cst_ros.cli import run_command
from cst_ros.core import policy_file as pf
from cst_ros.core.evaluation import METRIC_LABEL
from cst_ros.core.tasks import is_module_kind

SUBCOMMANDS = ("export", "show")
PROG = "cst-ros policy"


def cst_ros_version() -> str:
    """The installed cst_ros's version ("unknown" where it is not installed)."""
    try:
        return metadata.version("cst_ros")
    except metadata.PackageNotFoundError:
        return "unknown"


def fvi_nodes() -> dict[str, str]:
    """The launch's FVI nodes: {node name: its Psi topic}, the source's first."""
    from cst_ros.bag_evaluate import PSI

    return {topic.removesuffix("/psi"): topic for topic in PSI.values()}


def _result_score(latest, node, psi, run_id, metric):
    """The recorded result's score of ``node``'s policy, as the controller takes it: of
    this run, not failed, and (a target arm) for this very Psi; else None."""
    import numpy as np

    from cst_ros.launch.graph import RESULTS
    from cst_ros.ros import messages as wire

    mode = next((m for m, t in RESULTS.items() if t == f"{node}/result"), None)
    if mode is None or RESULTS[mode] not in latest:
        return None
    result = wire.decode_json_object(latest[RESULTS[mode]], RESULTS[mode])
    if (run_id and result.get("run_id") != run_id) or "error" in result:
        return None
    if mode == "source":
        return result.get("source_score")
    if not np.array_equal(np.asarray(result.get("psi_alg4", []), dtype=float), psi):
        return None
    score = result.get(f"alg4_{metric}")
    return float(score) if score is not None else None


def result_order(bag: str | os.PathLike) -> dict[str, float]:
    """{FVI node: when its last result was recorded (log time, ns; inf: none)}."""
    from cst_ros.bag.reader import iter_raw
    from cst_ros.launch.graph import RESULTS

    nodes = {topic: topic.removesuffix("/result") for topic in RESULTS.values()}
    order = dict.fromkeys(nodes.values(), float("inf"))
    for m in iter_raw(bag, topics=list(nodes)):
        order[nodes[m.topic]] = m.log_time
    return order


def export_policy(
    bag: str | os.PathLike, policy: str = "best", allow: Sequence[str] = ()
) -> pf.PolicyFile:
    """The policy ``policy`` of the run recorded in ``bag`` as a PolicyFile (ValueError,
    MissingData or BagError in one line where the bag cannot give it)."""
    from cst_ros.bag_evaluate import EXPERIMENT, PI_TR, build_setup, read_run
    from cst_ros.core.closed_loop import Candidate, PolicySwitch, policy_problem
    from cst_ros.nodes.options import TARGET_ARMS
    from cst_ros.ros import messages as wire

    # the controller's names, but for a file: a run holds learned policies, not files
    if policy.startswith("file:") or policy_problem(policy):
        raise ValueError(f"policy: expected 'best', 'pi_tr' or 'fvi:<node>', got {policy!r}")
    latest, _ = read_run(bag, transitions=False)
    setup, desc = build_setup(latest, None, allow)
    run_id = wire.decode_experiment(latest[EXPERIMENT]).get("run_id", "")
    allowed = tuple(allow) + tuple(d["kind"] for d in desc.values())
    target = desc["target"]
    nodes = {n: t for n, t in fvi_nodes().items() if t in latest}
    available = (["pi_tr"] if PI_TR in latest else []) + [f"fvi:{n}" for n in nodes]

    def provenance(score, metric=setup.target.score_metric):
        return {
            "run_id": run_id,
            "bag": os.path.abspath(bag),
            "experiment": setup.name,
            "seed": setup.config.seed,
            "samples": setup.config.samples,
            "score": score,
            "score_metric": metric if score is not None else None,
            "exported_as": policy,
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "cst_ros": cst_ros_version(),
        }

    def pi_tr():
        rows = wire.decode_pi_tr(latest[PI_TR], target)
        d = len(target["state_names"])
        return pf.from_pi_tr(
            setup.transferred_policy(), rows[:, :d], rows[:, d], target, provenance(None), allowed
        )

    def greedy(node):
        features, psi = wire.decode_psi(latest[nodes[node]])
        role = "source" if nodes[node].startswith("/source/") else "target"
        metric = getattr(setup, role).score_metric
        score = _result_score(latest, node, psi, run_id, metric)
        prov = provenance(score, metric)
        return pf.from_psi(
            node, features, psi, setup.gamma(role), desc[role], prov, allowed
        ), score

    if policy == "best":
        switch = PolicySwitch("best")
        if PI_TR in latest:
            switch.offer(Candidate("pi_tr", pi_tr))
        # the controller's candidates, scored as it scores them, in the order their results
        # came (it keeps the acting policy on a tie: the first of equal scores drives)
        order = result_order(bag)
        for node in sorted(set(TARGET_ARMS) & set(nodes), key=order.get):
            made, score = greedy(node)
            if score is not None:
                switch.offer(Candidate(f"fvi:{node}", lambda m=made: m, score))
        if switch.current is None:
            raise ValueError(
                f"{bag}: no policy to export as 'best': no {PI_TR} and no scored FVI result"
            )
        return switch.current.policy()
    if policy not in available:
        raise ValueError(
            f"{bag}: the run has no policy {policy!r} (it has "
            f"{', '.join(available) if available else 'none'})"
        )
    if policy == "pi_tr":
        return pi_tr()
    return greedy(policy.removeprefix("fvi:"))[0]


def describe(policy_file: pf.PolicyFile) -> list[str]:
    """What ``show`` prints: the policy, its task, its score and where it came from."""
    p, a, t = policy_file.params, policy_file.arrays, policy_file.task
    prov = policy_file.provenance
    if policy_file.kind == "pi_tr":
        what = (
            f"pi_tr (Algorithm 3's LWR on {a['states'].shape[0]} (state, action) pairs; "
            f"n_neighbors {p['n_neighbors']}, beta2 {p['beta2']:g})"
        )
    else:
        what = (
            f"the greedy policy of {policy_file.name.removeprefix('fvi:')}'s Psi "
            f"({a['psi'].size} weights, features {p['features']}, gamma {p['gamma']:g})"
        )
    units = t.get("state_units") or []
    names = [f"{n} [{u}]" if u else n for n, u in zip(t["state_names"], units)] or t["state_names"]
    lines = [
        f"{policy_file.path or 'policy'}: {what}",
        f"task: {t['kind']} ({t.get('role', '?')}): {', '.join(names)}; {t.get('action_name')} "
        f"[{t.get('action_unit')}] in {[float(x) for x in t['actions']]}; dt {t['dt']:g} s",
    ]
    score = prov.get("score")
    metric = prov.get("score_metric")
    lines.append(
        "score: "
        + (
            f"{METRIC_LABEL.get(metric, metric)} {score:.4g} (its FVI node's recorded evaluation)"
            if score is not None
            else "none recorded (pi_tr has no score of its own in the graph)"
        )
    )
    keys = ("run_id", "experiment", "seed", "samples", "bag", "created", "cst_ros")
    lines.append(
        "from: " + ", ".join(f"{k} {prov[k]}" for k in keys if prov.get(k) not in (None, ""))
    )
    return lines


def _export(args):
    from cst_ros.bag.reader import BagError
    from cst_ros.bag_evaluate import MissingData

    try:
        policy_file = export_policy(args.bag, args.policy, args.allow_kind)
    except (BagError, MissingData, KeyError) as exc:  # an unreadable or incomplete run
        raise ValueError(f"{args.bag}: cannot export: {exc}") from None
    try:
        pf.save_policy(args.out, policy_file)
    except OSError as exc:
        raise ValueError(f"cannot write {args.out}: {exc.strerror or exc}") from None
    score = policy_file.provenance.get("score")
    print(
        f"{args.out}: {policy_file.name} ({policy_file.kind}) for {policy_file.describe_task()}"
        + (f", score {score:.4g}" if score is not None else "")
    )


def _show(args):
    try:
        policy_file = pf.load_policy(args.file, args.allow_kind)
    except ValueError as exc:
        kind = _task_kind(args.file)
        if is_module_kind(kind) and kind not in args.allow_kind:
            raise ValueError(
                f"{exc}; pass --allow-kind {kind} (only for a file you trust)"
            ) from None
        raise
    if args.json:
        header = policy_file.to_json()
        header["arrays"] = {k: list(v.shape) for k, v in policy_file.arrays.items()}
        print(json.dumps(header, indent=1))
    else:
        print("\n".join(describe(policy_file)))


def _task_kind(path):
    """The task kind a policy file names, or None (read as plain JSON, nothing imported)."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)["task"]["kind"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def add_allow_kind(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--allow-kind",
        action="append",
        default=[],
        metavar="KIND",
        help="a package.module:Class system kind the bag or file may name and that may "
        "therefore be imported (repeatable; only for a bag or file you trust)",
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="sub", required=True, metavar="{export,show}")
    e = sub.add_parser("export", help="write a learned policy of a recorded run to a file")
    e.add_argument("bag", help="a bag recorded by `cst-ros launch` (runs/<name>/<name>.mcap)")
    e.add_argument("--out", required=True, metavar="FILE", help="the policy file to write")
    e.add_argument(
        "--policy",
        default="best",
        metavar="POLICY",
        help="pi_tr | fvi:<FVI node, e.g. /target/fvi_transfer> | best (default: the policy "
        "the controller's `best` drives with: the FVI policy whose recorded result scores "
        "highest, pi_tr if none has one)",
    )
    add_allow_kind(e)
    e.set_defaults(run=_export)
    s = sub.add_parser("show", help="what a policy file holds: policy, task, score, origin")
    s.add_argument("file", help="a policy file (`cst-ros policy export`)")
    s.add_argument("--json", action="store_true", help="the file's header as JSON")
    add_allow_kind(s)
    s.set_defaults(run=_show)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(sys.argv[1:] if argv is None else argv)
    return run_command(f"{PROG} {args.sub}", lambda: args.run(args), said=(ValueError,))
