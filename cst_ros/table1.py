"""`cst-ros table1`: the paper's Table 1 reproduced offline with the core library."""

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from .cli import EXIT_INTERRUPTED, CommandError, command, fail
from .core.config import (
    EXPERIMENTS,
    MAX_SAMPLES,
    SAMPLE_LIMIT_WHY,
    ExperimentConfig,
    apply_overrides,
    flatten,
    samples_problem,
)
from .core.evaluation import METRIC_LABEL
from .core.experiment import (
    ARMS,
    GridRun,
    paired_differences,
    run_grid_jobs,
    speedups,
    summarize,
)
from .core.reference import add_reference, reference_rewards
from .core.time_to_event import arm_time_to_event, rmst_speedups
from .plotting import pyplot

# what the reward columns of an experiment hold, by its target's score metric
METRIC_TEXT = {
    "final_reward": "final-state reward averaged over the evaluation start states",
    "mean_reward": "per-step reward averaged over the horizon and the evaluation start states",
    "return": "episode return (undiscounted, to a terminal state or the task's episode "
    "length) averaged over the evaluation start states",
}

# Table 1 of the paper: reward and time [min] to converge, without and with transfer.
PAPER_TABLE1 = {
    "mass_spring": {
        1000: (1.7, 6.5, 3.9, 4.5),
        5000: (8.7, 27, 9.1, 9.5),
        10000: (9.9, 43, 9.9, 11.8),
    },
    "pendulum_cartpole": {
        1000: (1.4, 10, 3.1, 7),
        5000: (6.09, 32, 8.4, 15),
        10000: (9.9, 160, 9.9, 27),
    },
}
SCHEMA_VERSION = 3


def grid_parser(
    prog: str, description: str, json_help: str, plot_help: str
) -> argparse.ArgumentParser:
    """The parser of ``table1`` or ``speedup`` with the options they share (experiments,
    seeds, workers, output)."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument(
        "--experiment",
        default="all",
        help="all (the paper's two experiments, the default), an experiment under config/ "
        "(e.g. mass_spring), or the path of an experiment file",
    )
    p.add_argument("--seeds", type=int, default=10, help="number of seeds (default 10)")
    p.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument(
        "--workers", type=int, default=0, help="worker processes (default: one per core)"
    )
    p.add_argument("--json", metavar="PATH", help=json_help)
    p.add_argument("--plot", metavar="PATH.png", help=plot_help + " (needs matplotlib)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a parameter of every experiment, e.g. target.features=rbf5 "
        "or fvi.sample_handling=replace (repeatable)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument(
        "--resume",
        metavar="PARTIAL.json",
        help="take the seeds a partial JSON (a run stopped by Ctrl-C, or one where seeds "
        "failed) finished, and run only the rest; the same command line otherwise",
    )
    return p


def grid_document(
    command: str, schema: int, args: argparse.Namespace, run: "Grid", **fields: Any
) -> dict:
    """The JSON document of ``table1`` or ``speedup`` for ``run`` (what :func:`run_rows`
    returns): what both record (the schema, the experiments and overrides, seeds,
    timings, machine, references; ``partial`` and the failed seeds), then ``fields``."""
    return {
        "schema_version": schema,
        "command": command,
        "experiments": {p.experiment: p.to_dict() for p in run.params},
        "overrides": args.set,
        "seeds": list(run.seeds),
        "wall_seconds": run.wall,
        "reference_seconds": sum(r["seconds"] for r in (run.references or {}).values()),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "references": run.references,
        **partial_fields(run.grid),
        **fields,
    }


def partial_fields(grid: GridRun) -> dict[str, Any]:
    """``partial`` (some seed has no rows: it failed, or Ctrl-C came first), ``failed``
    (experiment, seed, error line) and ``missing`` (the seeds without rows)."""
    return {
        "partial": bool(grid.missing),
        "interrupted": grid.interrupted,
        "failed": [
            {"experiment": e, "seed": s, "error": x} for (e, s), x in grid.failures.items()
        ],
        "missing": [{"experiment": e, "seed": s} for e, s in grid.missing],
    }


def check_grid_arguments(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if args.seeds < 1:
        p.error("--seeds must be >= 1")
    args.experiments = list(EXPERIMENTS) if args.experiment == "all" else [args.experiment]


def check_sample_count(p: argparse.ArgumentParser, flag: str, n: int) -> None:
    """A sample count in [1, MAX_SAMPLES], the sample limit of every command."""
    if not 1 <= n <= MAX_SAMPLES:
        p.error(f"{flag} {n}: out of range [1, {MAX_SAMPLES}] ({SAMPLE_LIMIT_WHY})")


def grid_samples_problem(
    params: Sequence[ExperimentConfig],
    sample_counts: Sequence[int],
    workers: int | None,
    seeds: int,
) -> str | None:
    """The sample limit of each experiment at the grid's largest count (its target task's
    and this machine's memory for the grid's worker processes), before any work starts."""
    workers = workers or min(len(params) * seeds, os.cpu_count() or 1)
    for config in params:
        problem = samples_problem(
            config.with_values({"samples": max(sample_counts)}),
            workers,
            f"the grid's {workers} worker process(es), one arm each at a time,",
        )
        if problem:
            return f"{config.experiment}: {problem}"
    return None


@dataclass
class Grid:
    """What :func:`run_rows` ran: the experiments, the seeds, every finished row, the grid's
    wall seconds, R_ref of each experiment (None when Ctrl-C came first) and the
    ``GridRun`` (which seeds failed or were not run)."""

    params: list[ExperimentConfig]
    seeds: range
    rows: list[dict[str, Any]]
    wall: float
    references: dict[str, dict[str, Any]] | None
    grid: GridRun


def run_rows(args: argparse.Namespace, prog: str, sample_counts: Sequence[int]) -> Grid:
    """Load the experiments (with ``--set``), run the grid (taking ``--resume``'s finished
    seeds) and the reference controllers, printing progress; the rows get the reference
    fields (``reference.add_reference``).  A seed that fails is one line on stderr and the
    others go on; after a Ctrl-C the references are not computed (``references`` None).
    Raises CommandError when the parameters or the partial file cannot be used."""
    try:
        params = [
            apply_overrides(ExperimentConfig.from_yaml(e), args.set) for e in args.experiments
        ]
        problem = grid_samples_problem(params, sample_counts, args.workers, args.seeds)
        if problem:
            raise ValueError(problem)
    except (ValueError, OSError) as exc:
        raise CommandError(str(exc)) from None
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    done = load_partial(args.resume, prog, params, seeds, sample_counts) if args.resume else {}
    t0 = time.perf_counter()

    def say(message):
        if not args.quiet:
            print(message, file=sys.stderr, flush=True)

    if done:
        say(f"--resume {args.resume}: {len(done)} seed run(s) taken, the rest run")

    def progress(count, total, label):
        say(f"[{count}/{total}] {label} ({time.perf_counter() - t0:.1f} s)")

    def failed(experiment, seed, line):
        print(
            f"cst-ros {prog}: {experiment} seed {seed} failed: {line}; the other seeds go on",
            file=sys.stderr,
            flush=True,
        )

    grid = run_grid_jobs(
        params,
        seeds,
        sample_counts,
        workers=args.workers or None,
        progress=progress,
        failed=failed,
        done=done,
    )
    wall = time.perf_counter() - t0
    rows, references = grid.all_rows(), None
    if grid.interrupted:
        return Grid(params, seeds, rows, wall, None, grid)
    try:
        references = {}
        for p in params:
            finished = [s for s in seeds if (p.experiment, s) in grid.rows]
            if finished:  # R_ref of the seeds that have rows
                references[p.experiment] = reference_rewards(p, finished, progress=say)
    except KeyboardInterrupt:  # the rows are whole; only R_ref is missing
        grid.interrupted = True
        return Grid(params, seeds, rows, wall, None, grid)
    for ref in references.values():
        say(
            f"{ref['experiment']}: R_ref ({ref['reference_kind']}) {ref['monitor_mean']:.3f} "
            f"({ref['cached']} of {2 * len(ref['per_seed'])} cached, {ref['seconds']:.1f} s)"
        )
    add_reference(rows, references)
    return Grid(params, seeds, rows, wall, references, grid)


def load_partial(
    path: str,
    prog: str,
    params: Sequence[ExperimentConfig],
    seeds: Sequence[int],
    sample_counts: Sequence[int],
) -> dict[tuple[str, int], list[dict[str, Any]]]:
    """The finished seed runs of the JSON at ``path`` (a partial ``prog`` document, or a
    whole one) that belong to this grid: {(experiment, seed): rows}.  Raises CommandError
    if it is not such a file, or if an experiment of both has other parameters, or its
    rows other sample counts."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
        written = doc["command"], doc["experiments"], doc["rows"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CommandError(f"--resume {path}: not a {prog} JSON ({exc})") from None
    if written[0] != prog:
        raise CommandError(f"--resume {path}: written by cst-ros {written[0]}, not {prog}")
    mine = {p.experiment: p for p in params}
    for name, theirs in written[1].items():
        if name in mine:
            now = flatten(json.loads(json.dumps(mine[name].to_dict())))
            then = flatten(theirs)
            differ = sorted(k for k in now.keys() | then.keys() if now.get(k) != then.get(k))
            if differ:
                shown = ", ".join(
                    f"{k}: {then.get(k)!r} there, {now.get(k)!r} here" for k in differ[:3]
                )
                raise CommandError(
                    f"--resume {path}: its {name} has other parameters ({shown}"
                    f"{', ...' if len(differ) > 3 else ''}); resume with the same ones"
                )
    jobs = {}
    for row in written[2]:
        key = (row["experiment"], row["seed"])
        if key[0] in mine and key[1] in seeds:
            jobs.setdefault(key, []).append(row)
    want = sorted((int(n), arm) for n in sample_counts for arm in ARMS)
    for (name, seed), rows in jobs.items():
        have = sorted((r["samples"], r["arm"]) for r in rows)
        if have != want:
            raise CommandError(
                f"--resume {path}: {name} seed {seed} has rows for samples "
                f"{sorted({n for n, _ in have})}, this run needs {sorted({n for n, _ in want})}"
            )
    return jobs


def end_early(prog: str, schema: int, args: argparse.Namespace, run: Grid, **fields: Any) -> int:
    """The end of a grid command with nothing to tabulate (Ctrl-C came first, or every seed
    failed): the finished rows written as a partial document (``fields`` added), and
    :func:`finish`'s exit code; raises CommandError when no seed run finished."""
    doc = grid_document(prog, schema, args, run, **fields, rows=run.rows)
    if run.grid.interrupted:
        return finish(prog, args, run, doc)
    if args.json:
        write_partial(args, prog, doc)
    raise CommandError("every seed run failed (each reason above)")


def write_partial(args: argparse.Namespace, prog: str, doc: dict[str, Any]) -> str:
    """Write ``doc`` (marked partial) to ``--json``, or to runs/<prog>_<time>.partial.json
    without it; its path."""
    path = args.json or os.path.join(
        "runs", time.strftime(f"{prog}_%Y_%m_%d-%H_%M_%S.partial.json")
    )
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(doc, f, indent=1)
    return path


def finish(prog: str, args: argparse.Namespace, run: Grid, doc: dict[str, Any]) -> int:
    """The exit code of a grid command whose output is ``doc``: after a Ctrl-C, ``doc``
    (the finished rows, marked partial) written and 130; with a failed seed, 1 after one
    line naming them; else 0."""
    grid, prog_name = run.grid, f"cst-ros {prog}"
    if grid.interrupted:
        path = write_partial(args, prog, doc)
        print(
            f"{prog_name}: interrupted: {len(grid.rows)} of {len(grid.jobs)} seed runs "
            f"finished; wrote them to {path} (partial); add `--resume {path}` to the same "
            "command to run only the rest",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_INTERRUPTED
    if grid.failures:
        names = ", ".join(f"{e} seed {s}" for e, s in grid.failures)
        return fail(
            prog_name,
            f"{len(grid.failures)} of {len(grid.jobs)} seed runs failed: {names} (each "
            "reason above; the table and --json hold the others, marked partial)",
        )
    return 0


def speedup_entries(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every speed-up entry of ``rows``: the paired ratio over both-reached seeds against
    the best arm (as before) and against the reference controller, and the restricted
    mean time ratios (``metric`` ``rmst_rounds`` / ``rmst_seconds``)."""
    return speedups(rows) + speedups(rows, near_optimal="reference") + rmst_speedups(rows)


def add_time_to_event(summary: list[dict[str, Any]], rows: list[dict[str, Any]]) -> None:
    """Per summary entry (experiment x samples x arm): ``reference_kind``,
    ``reached_reference`` (runs that reached 0.95 x R_ref), ``rmst_rounds`` /
    ``rmst_seconds`` and their ``budget_rounds`` / ``budget_seconds``."""
    by = {(e["experiment"], e["samples"], e["arm"]): e for e in arm_time_to_event(rows)}
    for entry in summary:
        t = by.get((entry["experiment"], entry["samples"], entry["arm"]))
        if t is not None:
            entry["reference_kind"] = t["reference_kind"]
            entry["reached_reference"] = t["reached"]
            for m in ("rounds", "seconds"):
                entry[f"rmst_{m}"] = t[f"rmst_{m}"]
                entry[f"budget_{m}"] = t[f"budget_{m}"]


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    p = grid_parser(
        "cst-ros table1",
        "Reproduce Table 1 of the paper offline: both experiments, every arm (transfer, "
        "no_transfer, uniform, guarded), several seeds, printed next to the paper's figures.",
        "write all rows, the summary, paired differences and speed-ups as JSON",
        "write reward vs samples",
    )
    p.add_argument(
        "--samples",
        default="1000,5000,10000",
        help="comma-separated target sample counts (default 1000,5000,10000)",
    )
    args = p.parse_args(argv)
    check_grid_arguments(p, args)
    try:
        args.samples = [int(s) for s in args.samples.split(",") if s.strip()]
    except ValueError:
        p.error(f"--samples: expected comma-separated integers, got {args.samples!r}")
    if not args.samples:
        p.error("--samples: at least one count")
    for n in args.samples:
        check_sample_count(p, "--samples", n)
    return args


def _cell(entry, key, fmt="{:.2f}"):
    m = entry[key]
    if m["mean"] is None:
        return "-"
    ci = "" if m["ci95"] != m["ci95"] else f"±{fmt.format(m['ci95'])}"
    return f"{fmt.format(m['mean'])}{ci}"


def _reasons(entry):
    return ",".join(f"{k}:{v}" for k, v in entry["stop_reasons"].items())


def format_table(
    summary: list[dict[str, Any]],
    experiments_order: Sequence[str],
    paired: Sequence[dict[str, Any]] = (),
    speedup: Sequence[dict[str, Any]] = (),
) -> str:
    """The summary as text, one block per experiment, paper figures alongside, then the
    paired differences transfer - baseline and the speed-ups to a near-optimal policy."""
    lines = []
    by = {(e["experiment"], e["samples"], e["arm"]): e for e in summary}
    for exp in experiments_order:
        counts = sorted({e["samples"] for e in summary if e["experiment"] == exp})
        if not counts:
            continue
        arms = [a for a in ARMS if (exp, counts[0], a) in by]
        seeds = by[(exp, counts[0], arms[0])]["seeds"]
        metric = by[(exp, counts[0], arms[0])].get("score_metric", "final_reward")
        lines.append(f"\n{exp}  ({seeds} seeds, mean ± 95% CI; reward = {METRIC_TEXT[metric]})")
        head = (
            f"{'samples':>7} | {'arm':<11} | {'reward A1':>12} | {'reward A4':>12} | "
            f"{'A4 rounds':>9} | {'A4 s':>11} | {'near-opt':>8} | {'rounds→near':>11} | "
            f"{'s→near':>11} | {'near-ref':>8} | {'RMST rds':>9} | {'pi_tr':>11} | "
            f"{'paper':>5} | {'min':>4} | stops"
        )
        lines.append(head)
        lines.append("-" * len(head))
        for n in counts:
            paper = PAPER_TABLE1.get(exp, {}).get(n)
            for arm in arms:
                e = by[(exp, n, arm)]
                off = {"transfer": 2, "no_transfer": 0}.get(arm)
                pr = (
                    f"{paper[off]:>5g} | {paper[off + 1]:>4g}"
                    if paper and off is not None
                    else f"{'-':>5} | {'-':>4}"
                )
                pi_tr = _cell(e, f"pi_tr_{metric}") if arm == "transfer" else "-"
                if arm == "guarded":  # how often the guard let pi_tr seed Algorithm 4
                    pi_tr = f"TL {e['guard_accepted']}/{e['seeds']}"
                near_ref, rmst = "-", "-"
                if "reached_reference" in e:
                    near_ref = f"{e['reached_reference']:>3}/{e['seeds']:<4}"
                    rmst = f"{e['rmst_rounds']:.1f}/{e['budget_rounds']}"
                lines.append(
                    f"{n:>7} | {arm:<11} | {_cell(e, f'fixed_{metric}'):>12} | "
                    f"{_cell(e, f'alg4_{metric}'):>12} | "
                    f"{_cell(e, 'alg4_iterations', '{:.1f}'):>9} | "
                    f"{_cell(e, 'alg4_total_seconds', '{:.3f}'):>11} | "
                    f"{e['reached']:>3}/{e['seeds']:<4} | "
                    f"{_cell(e, 'alg4_rounds_to_near_optimal', '{:.1f}'):>11} | "
                    f"{_cell(e, 'alg4_seconds_to_near_optimal', '{:.3f}'):>11} | "
                    f"{near_ref:>8} | {rmst:>9} | {pi_tr:>11} | {pr} | {_reasons(e)}"
                )
    if paired:
        lines.append("\npaired differences arm - baseline (mean ± 95% CI over seeds)")
        for d in paired:
            if d["mean"] is None:
                continue
            ci = "" if d["ci95"] != d["ci95"] else f" ± {d['ci95']:.2f}"
            lines.append(
                f"  {d['experiment']:<18} n={d['samples']:<6} {d['arm']:<8} "
                f"vs {d['baseline']:<11} "
                f"{d['metric']:<20} {d['mean']:+.2f}{ci}"
            )
    if speedup:
        lines += format_speedups(speedup)
    lines.append(
        "\nA1 = Algorithm 1 on the prior's samples (the paper's Figures 3-4); "
        "A4 = Algorithm 4 from them (Table 1's time). A4 s = the arm's seconds "
        "(prior sampling + rounds; transfer adds building chi and pi_tr). "
        "near-opt = runs whose greedy policy reached 0.95 x the best monitor reward "
        "of any arm; near-ref = 0.95 x R_ref, the reference controller's monitor reward; "
        "RMST rds = restricted mean rounds to near-ref / the round cap (a run that never "
        "gets there counts as the cap). guarded = transfer where the negative-transfer "
        "guard accepted pi_tr (TL k/n: in k of n seeds), else no_transfer; its seconds "
        "add the guard's. Paper minutes are on a 2.2 GHz core, ours are seconds."
    )
    return "\n".join(lines)


def format_speedup(s: dict[str, Any]) -> str:
    """One speed-up entry as a line."""
    if s["geomean"] is None:
        value = "n/a"
    elif s["ci95_low"] is None:
        value = f"{s['geomean']:.2f}x"
    else:
        value = f"{s['geomean']:.2f}x [{s['ci95_low']:.2f}, {s['ci95_high']:.2f}]"
    extra = ""
    if s["metric"].startswith("rmst_"):
        budget = (
            f"{s['budget']:g} rounds" if s["metric"] == "rmst_rounds" else f"{s['budget']:.2f} s"
        )
        extra = f"budget {budget}, p={s['p_value']:.2g}; "
    elif "both_reached" in s:
        extra = f"both reached {s['both_reached']}; "
    return (
        f"{s['experiment']:<18} n={s['samples']:<6} vs {s['baseline']:<11} "
        f"{s['metric']:<12} {value:<22} {extra}reached: transfer {s['reached_tl']}/"
        f"{s['seeds']}, {s['baseline']} {s['reached_baseline']}/{s['seeds']}"
    )


SPEEDUP_SECTIONS = (
    (
        "reference",
        ("rmst_rounds", "rmst_seconds"),
        "restricted mean time to near-optimal (0.95 x R_ref; a run that never gets there "
        "counts at the budget), ratio baseline / transfer: geometric mean of the per-seed "
        "ratios, 95% CI (Student-t on the log ratios), p = one-sided paired sign-flip test",
    ),
    (
        "reference",
        ("rounds", "seconds"),
        "speed-up to near-optimal (0.95 x R_ref), baseline / transfer: paired geometric "
        "mean, 95% CI, over the seeds where both reached it",
    ),
    (
        "best_arm",
        ("rounds", "seconds"),
        "as before: near-optimal = 0.95 x the best monitor reward any arm of the seed "
        "reached, over the seeds where both reached it",
    ),
)


def format_speedups(entries: Sequence[dict[str, Any]], paper: dict | None = None) -> list[str]:
    """The speed-up entries as text, a block per kind (``SPEEDUP_SECTIONS``); ``paper``:
    the paper's speed-up by experiment, printed alongside."""
    lines = []
    for near, metrics, title in SPEEDUP_SECTIONS:
        mine = [
            s
            for s in entries
            if s.get("near_optimal", "best_arm") == near and s["metric"] in metrics
        ]
        if not mine:
            continue
        lines.append(f"\n{title}:")
        for s in mine:
            ref = (paper or {}).get(s["experiment"])
            lines.append("  " + format_speedup(s) + (f"   (paper: {ref}x)" if ref else ""))
    return lines


def format_references(references: dict[str, dict[str, Any]]) -> str:
    """R_ref of each experiment: the reference controller, its mean monitor and evaluation
    reward over the seeds, and what it cost."""
    lines = ["reference controller (near-optimal = monitor reward >= 0.95 x R_ref):"]
    for name, ref in references.items():
        c = ref.get("controller") or {}
        grid = f", grid {'x'.join(map(str, c['spec']['counts']))}" if c.get("nodes") else ""
        lines.append(
            f"  {name:<18} {ref['reference_kind']:<18} depth {c.get('spec', {}).get('depth')}"
            f"{grid}: R_ref {ref['monitor_mean']:.3f} on the monitor states, "
            f"{ref['evaluation_mean']:.3f} on the evaluation starts (mean of "
            f"{len(ref['per_seed'])} seeds; {ref['seconds']:.1f} s, {ref['cached']} "
            f"of {2 * len(ref['per_seed'])} from the cache)"
        )
    return "\n".join(lines)


ARM_STYLES = {"transfer": "o-", "no_transfer": "s--", "uniform": "^:", "guarded": "d-."}


def plot(summary: list[dict[str, Any]], path: str | os.PathLike) -> None:
    """Reward vs samples, every arm, one panel per experiment."""
    plt = pyplot()
    exps = sorted({e["experiment"] for e in summary})
    fig, axes = plt.subplots(1, len(exps), figsize=(6 * len(exps), 4.2), squeeze=False)
    for ax, exp in zip(axes[0], exps):
        for arm, style in ARM_STYLES.items():
            es = sorted(
                (e for e in summary if e["experiment"] == exp and e["arm"] == arm),
                key=lambda e: e["samples"],
            )
            if not es:
                continue
            metric = es[0].get("score_metric", "final_reward")
            for key, alpha, tag in ((f"fixed_{metric}", 1.0, "A1"), (f"alg4_{metric}", 0.5, "A4")):
                ax.errorbar(
                    [e["samples"] for e in es],
                    [e[key]["mean"] for e in es],
                    yerr=[0 if e[key]["ci95"] != e[key]["ci95"] else e[key]["ci95"] for e in es],
                    fmt=style,
                    alpha=alpha,
                    capsize=3,
                    label=f"{arm} ({tag})",
                )
        ax.set_title(exp)
        ax.set_xlabel("target samples")
        metric = next(
            e.get("score_metric", "final_reward") for e in summary if e["experiment"] == exp
        )
        ax.set_ylabel(METRIC_LABEL[metric])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    save(fig, path)


def save(fig: Any, path: str | os.PathLike) -> None:
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)


@command("cst-ros table1")
def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    run = run_rows(args, "table1", args.samples)
    if run.grid.interrupted or not run.rows:
        return end_early("table1", SCHEMA_VERSION, args, run, samples=args.samples)
    rows, references = run.rows, run.references
    summary, paired, speedup = summarize(rows), paired_differences(rows), speedup_entries(rows)
    add_time_to_event(summary, rows)
    # the guard's arm against both arms it chooses between
    paired += paired_differences(rows, arm="guarded", baselines=("no_transfer", "transfer"))
    names = [r["experiment"] for r in rows]
    print(format_table(summary, list(dict.fromkeys(names)), paired, speedup))
    print(f"\ngrid wall time: {run.wall:.1f} s ({len(rows)} runs)")
    print(format_references(references))
    doc = grid_document(
        "table1",
        SCHEMA_VERSION,
        args,
        run,
        samples=args.samples,
        paper_table1={
            e: {
                str(n): dict(zip(("no_tl_reward", "no_tl_minutes", "tl_reward", "tl_minutes"), v))
                for n, v in t.items()
            }
            for e, t in PAPER_TABLE1.items()
        },
        summary=summary,
        paired=paired,
        speedup=speedup,
        rows=rows,
    )
    write_outputs(args, doc, lambda path: plot(summary, path))
    return finish("table1", args, run, doc)


def write_outputs(
    args: argparse.Namespace, doc: dict[str, Any], draw: Callable[[str], None]
) -> None:
    """``doc`` to ``--json`` and ``draw(path)`` to ``--plot``, where they are given."""
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=1)
        print(f"wrote {args.json}")
    if args.plot:
        draw(args.plot)
        print(f"wrote {args.plot}")
