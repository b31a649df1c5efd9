"""`cst-ros task check / new`: check a task against the contract, or write a new one.

``check KIND`` (a built-in, ``gymnasium:<env id>``, an installed entry point or
``package.module:Class``, imported because you named it) or ``check FILE.yaml`` (both tasks
of an experiment file, with its parameters) prints one line per check and exits 1 if one
fails: the contract (``core.tasks``' check, the JointState view's rule included), the
JointState view, units, the task description its simulator would publish, a step and a
reward on box samples (finite successors within the controller's box margin, finite
rewards) and the time per 10^4 successors.

``new NAME [--dir DIR]`` writes ``DIR/NAME/NAME.py`` (a System subclass that passes
``check`` as written, with comments on what to change) and ``DIR/NAME/NAME.yaml`` (an
experiment from the built-in inverted pendulum to it, which runs as written: its kind
``NAME:Class`` is imported from the file's folder, docs/tasks.md).

Errors are one line ``cst-ros task <sub>: error: ...`` on stderr with exit code 1; a wrong
command line exits 2, Ctrl-C 130.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import keyword
import math
import os
import re
import string
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np

from cst_ros.cli import run_command

SUBCOMMANDS = ("check", "new")
PROG = "cst-ros task"
SUCCESSORS = 10_000  # the timing's unit: successors P(s, a)
SLOW_S = 1.0  # per 10^4 successors: a grid of Table 1 would then take hours
# problems of the contract check that are the JointState view's
VIEW_PARTS = ("joint", "actuated_joint", "unobserved")


@dataclass(frozen=True)
class Check:
    """One line of ``task check``: status ``ok`` / ``warn`` / ``FAIL`` / ``skip``."""

    status: str
    name: str
    text: str

    def line(self) -> str:
        return f"{self.status:<4}  {self.name:<11}  {self.text}"


def check_kind(
    kind: str, params: Mapping[str, Any] | None = None, samples: int = 1000, seed: int = 0
) -> list[Check]:
    """Every check of ``task check`` on ``kind`` built with ``params`` (its defaults
    otherwise) on ``samples`` box states: one Check each."""
    from cst_ros.core import tasks
    from cst_ros.core.systems import System

    try:
        cls = tasks.unchecked_class(kind)
    except ValueError as exc:
        return [Check("FAIL", "kind", str(exc))]
    problems = tasks.contract_problems(cls)
    view = [p for p in problems if p.lower().startswith(VIEW_PARTS)]
    rest = [p for p in problems if p not in view]
    where = f"{getattr(cls, '__module__', '?')}.{getattr(cls, '__qualname__', cls)}"
    out = [
        Check("FAIL", "contract", "; ".join(rest))
        if rest
        else Check("ok", "contract", f"{where} meets the task contract (docs/tasks.md)")
    ]
    if not (isinstance(cls, type) and issubclass(cls, System)):
        return out
    try:  # not make_system: that refuses what the lines below report part by part
        system = cls(**dict(params or {}))
        system.kind = kind
    except Exception as exc:  # noqa: BLE001 - the plugin's own error, one line
        return [*out, Check("FAIL", "build", f"{kind}({_shown(params)}): {_one_line(exc)}")]
    parts = [
        ("joint view", lambda: [_view(system, view)]),
        ("units", lambda: [_units(system)]),
        ("description", lambda: [_description(system, kind, bool(problems))]),
        ("step", lambda: _step_and_reward(system, samples, seed)),
        ("timing", lambda: [_timing(system)]),
    ]
    for name, part in parts:
        try:
            out += part()
        except Exception as exc:  # noqa: BLE001 - the plugin's own error, one line
            out.append(Check("FAIL", name, _one_line(exc)))
    return out


def _view(system, problems):
    if problems:
        return Check("FAIL", "joint view", "; ".join(problems))
    if not system.joints:
        return Check(
            "warn",
            "joint view",
            "none (joints = ()): a controller cannot read this task's state from "
            "sensor_msgs/JointState",
        )
    joints = ", ".join(f"{j} ({p}, {v})" for j, p, v in system.joints)
    shown = {v for _, p, v in system.joints} | {p for _, p, _ in system.joints}
    missing = [n for n in system.state_names if n not in shown]
    tail = f"; not in the view: {', '.join(missing)}" if missing else "; covers every variable"
    return Check("ok", "joint view", f"{joints}; commands drive {system.actuated_joint}{tail}")


def _units(system):
    names = system.state_names
    unit = f" [{system.action_unit}]" if system.action_unit else ""
    action = f"{system.action_name}{unit} in {system.actions.tolist()}"
    if not system.state_units:
        return Check(
            "warn",
            "units",
            f"none given (state_units) for {', '.join(names)}: chi's subspace search cannot "
            f"compare them; {action}; dt {system.dt:g} s",
        )
    shown = ", ".join(f"{n} [{u}]" for n, u in zip(names, system.state_units))
    return Check("ok", "units", f"{shown}; {action}; dt {system.dt:g} s")


def _description(system, kind, broken):
    from cst_ros.core.task_description import TaskDescription

    if broken:
        return Check("skip", "description", "the nodes refuse a kind that breaks the contract")

    try:
        d = json.loads(json.dumps(system.describe(), allow_nan=False))
        d.update(role="target", subspace=list(system.state_names), features="quadratic")
        TaskDescription.from_dict(d, allow_modules=(kind,))
    except (TypeError, ValueError) as exc:
        return Check("FAIL", "description", f"what its simulator would publish: {exc}")
    return Check(
        "ok", "description", "the simulator's task description is valid JSON, rebuilds it"
    )


def _step_and_reward(system, samples, seed):
    from cst_ros.core._validation import MAX_ABS
    from cst_ros.core.closed_loop import check_box
    from cst_ros.core.policies import successor_rewards

    S = system.sample_states(np.random.default_rng(seed), samples)
    A, d = system.n_actions, system.state_dim
    where = f"{samples} box states x {A} actions"
    try:
        succ = system.successors(S)
    except Exception as exc:  # noqa: BLE001 - the plugin's own error, one line
        return [Check("FAIL", "step", f"{where}: {_one_line(exc)}"), Check("skip", "reward", "")]
    if succ.shape != (A, samples, d) or not np.isfinite(succ).all():
        bad = "not finite" if succ.shape == (A, samples, d) else f"shape {succ.shape}"
        return [
            Check("FAIL", "step", f"{where}: successors {bad}, expected finite ({A}, n, {d})"),
            Check("skip", "reward", ""),
        ]
    flat = succ.reshape(-1, d)
    width = system.state_high - system.state_low
    beyond = np.maximum(system.state_low - flat, flat - system.state_high) / width
    beyond[:, [system.state_names.index(a) for a in system.angle_names]] = 0.0
    worst = np.unravel_index(np.argmax(beyond), beyond.shape)
    try:  # the controller's rule, on the successor farthest out
        check_box(system, flat[worst[0]])
        step = Check(
            "ok",
            "step",
            f"{where}: finite successors, at most {max(beyond[worst], 0.0):.2f} box widths "
            f"beyond the box ({system.state_names[worst[1]]})",
        )
    except ValueError as exc:
        step = Check("FAIL", "step", f"{where}: a successor {exc} (dt, units or dynamics?)")
    try:
        R, alive = successor_rewards(system, S, succ)
    except Exception as exc:  # noqa: BLE001 - the plugin's own error, one line
        return [step, Check("FAIL", "reward", f"{where}: {_one_line(exc)}")]
    if not np.isfinite(R).all() or np.abs(R).max() > MAX_ABS:
        return [step, Check("FAIL", "reward", f"{where}: not finite or beyond |r| <= {MAX_ABS:g}")]
    if system.state_reward:  # R(s): of the successors too, where FVI's targets take it
        R = np.concatenate([R.ravel(), system.reward(flat)])
    text = f"{R.size} samples: in [{R.min():.4g}, {R.max():.4g}]"
    if system.episodic:
        text += f"; {np.mean(~alive):.1%} of the successors terminal"
    if R.min() == R.max() and not system.episodic:
        text += ": the same on every sample (a sparse goal they all missed, or no reward?)"
        return [step, Check("warn", "reward", text)]
    return [step, Check("ok", "reward", text)]


def _timing(system):
    from cst_ros.core.systems import CartPole

    def per_successors(sys_):
        n = math.ceil(SUCCESSORS / sys_.n_actions)
        S = sys_.sample_states(np.random.default_rng(1), n)
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            sys_.successors(S)
            best = min(best, time.perf_counter() - t0)
        return best * SUCCESSORS / (n * sys_.n_actions)

    try:
        t, ref = per_successors(system), per_successors(CartPole())
    except Exception as exc:  # noqa: BLE001 - the plugin's own error, one line
        return Check("FAIL", "timing", _one_line(exc))
    text = (
        f"{t * 1e3:.3g} ms per 10^4 successors ({t / ref:.2g}x the built-in cart-pole's "
        f"{ref * 1e3:.2g} ms, measured now; best of 3)"
    )
    if t > SLOW_S:
        return Check("warn", "timing", text + ": slow, a Table 1 grid would take hours")
    return Check("ok", "timing", text)


def _one_line(exc):
    return f"{type(exc).__name__}: {' '.join(str(exc).split())}"


def _shown(params):
    return ", ".join(f"{k}={v!r}" for k, v in (params or {}).items())


def tasks_of(target: str, assignments: Sequence[str] = ()) -> list[tuple[str, str, dict]]:
    """[(label, kind, parameters)] to check: a kind (with ``NAME=VALUE`` constructor
    parameters), or both tasks of an experiment file."""
    import yaml

    from cst_ros.core.config import ExperimentConfig, load_parameters

    if target.endswith((".yaml", ".yml")) or os.path.isfile(target):
        if assignments:
            raise ValueError("--set applies to a KIND, not to an experiment file")
        # the file's own values, not its validated config: that would refuse a task that
        # breaks the contract in one line, where the checks below say which part
        params, defaults = load_parameters(target), ExperimentConfig()
        out = []
        for role in ("source", "target"):
            section = params.get(role) if isinstance(params.get(role), dict) else {}
            system = dict(section.get("system") or {})
            kind = system.pop("kind", getattr(defaults, role).system["kind"])
            out.append((f"{role} {kind}", kind, system))
        return out
    params = {}
    for a in assignments:
        name, sep, text = a.partition("=")
        if not sep or not name:
            raise ValueError(f"--set: expected NAME=VALUE, got {a!r}")
        params[name] = yaml.safe_load(text)
    return [(target, target, params)]


def _check(args):
    if args.samples < 1:
        raise ValueError(f"--samples must be >= 1, got {args.samples}")
    failed = 0
    for label, kind, params in tasks_of(args.kind, args.set):
        print(f"{label}:")
        lines = check_kind(kind, params, args.samples)
        for c in lines:
            print("  " + c.line(), flush=True)
        bad = [c.name for c in lines if c.status == "FAIL"]
        failed += bool(bad)
        if bad:
            print(f"  {label}: {len(bad)} check(s) failed: {', '.join(bad)}")
    if failed:
        raise ValueError(f"{args.kind}: a check failed (the FAIL lines above)")


# -- task new ---------------------------------------------------------------------------
def class_name(name: str) -> str:
    """The class of task ``name``: ``my_arm`` -> ``MyArm``."""
    return "".join(part[:1].upper() + part[1:] for part in name.split("_") if part)


def name_problem(name: str) -> str | None:
    """Why ``name`` cannot be a new task's module (None if it can)."""
    from cst_ros.core.tasks import known_kinds

    if not re.fullmatch(r"[a-z][a-z0-9_]*", name) or keyword.iskeyword(name):
        return (
            f"{name!r} is not a lower-case Python module name (letters, digits, _; a letter "
            f"first): it names the task's module"
        )
    if name in known_kinds():
        return f"{name!r} is already a system kind; choose another name"
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin is not None:
        return f"{name!r} is an importable module already ({spec.origin}); choose another name"
    return None


def write_task(name: str, folder: str | os.PathLike = ".") -> tuple[str, str]:
    """Write ``folder/name/name.py`` and ``folder/name/name.yaml`` (the task template and
    its experiment file); their paths. ValueError if the name is unusable or the folder
    exists."""
    from cst_ros import templates

    problem = name_problem(name)
    if problem:
        raise ValueError(problem)
    where = os.path.normpath(os.path.join(folder, name))
    if os.path.exists(where):
        raise ValueError(f"{where} exists already; choose another name or --dir")
    cls = class_name(name)
    source = resources.files(templates).joinpath("task_template.py").read_text("utf-8")
    if "TemplateTask" not in source or 'kind = "template_task"' not in source:
        raise RuntimeError("the task template lost its class or kind name")
    source = source.replace("TemplateTask", cls).replace(
        'kind = "template_task"', f'kind = "{name}"'
    )
    experiment = string.Template(templates.EXPERIMENT).substitute(module=name, cls=cls)
    os.makedirs(where)
    task_path, experiment_path = (
        os.path.join(where, f"{name}.py"),
        os.path.join(where, f"{name}.yaml"),
    )
    with open(task_path, "w", encoding="utf-8") as f:
        f.write(source)
    with open(experiment_path, "w", encoding="utf-8") as f:
        f.write(experiment)
    return task_path, experiment_path


def _new(args):
    task_path, experiment_path = write_task(args.name, args.dir)
    cls = class_name(args.name)
    print(
        f"wrote {task_path} (the task: class {cls}, a rod pendulum until you change it) and "
        f"{experiment_path} (inverted_pendulum -> {args.name}:{cls})\nnext:\n"
        f"  cst-ros task check {experiment_path}\n"
        f"  cst-ros table1 --experiment {experiment_path} --seeds 2\n"
        f"  cst-ros launch {experiment_path} --drive 5"
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="sub", required=True, metavar="{check,new}")
    c = sub.add_parser("check", help="check a task: contract, joint view, a step, timing")
    c.add_argument(
        "kind",
        metavar="KIND|FILE",
        help="a system kind (cartpole, gymnasium:CartPole-v1, an entry point, "
        "package.module:Class) or an experiment file (both of its tasks)",
    )
    c.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="a constructor parameter of KIND (YAML value; repeatable)",
    )
    c.add_argument(
        "--samples", type=int, default=1000, help="box states of the step check (default 1000)"
    )
    c.set_defaults(run=_check)
    n = sub.add_parser("new", help="write a task template and an experiment file for it")
    n.add_argument("name", help="the task's module name (lower case), e.g. my_arm")
    n.add_argument("--dir", default=".", help="where to make the folder NAME/ (default: .)")
    n.set_defaults(run=_new)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(sys.argv[1:] if argv is None else argv)
    return run_command(f"{PROG} {args.sub}", lambda: args.run(args), said=(ValueError,))
