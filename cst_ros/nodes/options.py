"""Each node's own parameters (the experiment's are the typed config of cst_ros.core.config).

Here, not in the node modules, so that the check of a node's parameter overrides
(:func:`cst_ros.nodes.common.check_overrides`, which knows every node's names) imports no
node module: the nodes import it.
"""

from __future__ import annotations

from dataclasses import dataclass

from cst_ros.core.closed_loop import policy_problem
from cst_ros.core.config import MAX_SAMPLES, SAMPLE_LIMIT_WHY, Section, setting
from cst_ros.core.task_description import ROLES
from cst_ros.ros.messages import PI_TR

TARGET_ARMS = ("/target/fvi_transfer", "/target/fvi_no_transfer", "/target/fvi_uniform")


@dataclass(frozen=True)
class ControllerOptions(Section):
    """The controller's own parameters (the experiment's are in ``self.config``)."""

    role: str = setting("target", "which task of the experiment it drives", choices=ROLES)
    policy: str = setting(
        "best",
        "pi_tr | fvi:<FVI node, e.g. /target/fvi_transfer> | file:<policy file> | best (pi_tr "
        "at once, then each FVI policy whose result scores higher than the acting one); "
        "writable: a new value acts from the next state on",
        read_only=False,
    )
    pi_tr_topic: str = setting("/pi_tr", "the latched pi_tr pairs (transfer node)")
    candidates: tuple[str, ...] = setting(
        TARGET_ARMS, "FVI nodes whose <node>/psi and <node>/result 'best' weighs"
    )
    stale_periods: float = setting(
        3.0, "stop commanding after this many control periods without a state", range=(1.0, 1e4)
    )
    # the library's own roll-outs of pi_tr and the FVI policies leave the box by up to
    # 1.75 box widths (mass_spring velocities; seeds 100-101, both experiments, 100 steps)
    box_margin: float = setting(
        3.0,
        "refuse a state beyond the task's box by more than this many box widths",
        range=(0.0, 100.0),
    )
    drive_seconds: float = setting(
        0.0,
        "0 (and drive_steps 0): command whenever a policy acts; > 0: once the final policy "
        "acts (best: every candidate has a result), drive each leg (best: pi_tr, then the "
        "final policy) this long from the same reset state, then stop and publish ~/drive "
        "(an episodic task: one whole episode per leg)",
        unit="s",
        range=(0.0, 86400.0),
    )
    drive_steps: int = setting(
        0, "as drive_seconds, in control steps (instead of it)", range=(0, 10**7)
    )
    drive_start_seed: int = setting(
        -1,
        "the seed a drive's start state is drawn from (set as the simulator's reset_seed; "
        "-1: the experiment's seed)",
        range=(-1, 2**31 - 1),
    )
    reset_service: str = setting(
        "simulator/reset",
        "Trigger that gives a drive's start state; the simulator's parameters are at "
        "<its node>/set_parameters",
    )

    def check(self) -> None:
        problem = policy_problem(self.policy)
        if problem:
            raise ValueError(problem)
        if self.drive_seconds and self.drive_steps:
            raise ValueError("drive_seconds and drive_steps: set one of them, not both")
        if not self.reset_service.endswith("/reset"):
            raise ValueError(
                f"reset_service: expected '<simulator node>/reset', got {self.reset_service!r}"
            )

    @property
    def drives(self) -> bool:
        """Whether this controller drives (``--drive``) rather than commands forever."""
        return bool(self.drive_seconds or self.drive_steps)


MODES = ("source", "transfer", "no_transfer", "uniform")
MODELS = ("simulator", "learned")


@dataclass(frozen=True)
class FviOptions(Section):
    """The fvi node's own parameters (the experiment's are in ``self.config``)."""

    mode: str = setting("source", "what to learn", choices=MODES)
    autostart: bool = setting(True, "start as soon as the inputs are there", read_only=False)
    pi_tr_prefix: str = setting("/" + PI_TR.name, "transfer_node's pi_tr topic prefix")
    model: str = setting(
        "simulator",
        "what Algorithms 1 and 4 plan on (target modes): the simulator's model RPC, or a "
        "model learned from the task's `samples` published transitions (learned)",
        choices=MODELS,
    )


@dataclass(frozen=True)
class MapperOptions(Section):
    """The mapper's own parameters (the experiment's are in ``self.config``)."""

    n_source: int = setting(
        0,
        "n1: source transitions to use (0: 'samples')",
        range=(0, MAX_SAMPLES),
        why=SAMPLE_LIMIT_WHY,
    )
    n_target: int = setting(
        0,
        "n2: target transitions to use (0: 'samples')",
        range=(0, MAX_SAMPLES),
        why=SAMPLE_LIMIT_WHY,
    )


@dataclass(frozen=True)
class SimulatorOptions(Section):
    """The simulator's own parameters (the experiment's are in ``self.config``)."""

    role: str = setting("source", "which task of the experiment", choices=ROLES)
    n_transitions: int = setting(
        0,
        "transitions to publish (0: the 'samples' parameter)",
        range=(0, MAX_SAMPLES),
        why=SAMPLE_LIMIT_WHY,
    )
    batch_size: int = setting(500, "transition rows per message", range=(1, 1_000_000))
    publish_rate: float = setting(
        50.0,
        "transition messages per second",
        unit="Hz",
        range=(0.01, 10_000.0),
        read_only=False,
    )
    live: bool = setting(True, "step a live system at 1/dt Hz and publish joint_states")
    publish_transitions: bool = setting(
        True, "publish the transition set (off when a bag replay provides it)"
    )
    autostart: bool = setting(
        True,
        "publish the transitions at start-up; if false, on the first ~/publish_transitions call",
    )
    reset_seed: int = setting(
        -1,
        "~/reset's start state: -1, the next draw of the live system's generator (seeded "
        "with 'seed'); k >= 0, the one start the task's start distribution gives from seed "
        "k, at every reset (a drive's legs start from the same state)",
        range=(-1, 2**31 - 1),
        read_only=False,
    )


@dataclass(frozen=True)
class TransferOptions(Section):
    """The transfer node's own parameters (the experiment's are in ``self.config``)."""

    source_psi_topic: str = setting("source/fvi/psi", "where pi1*'s Psi is published")
    query_threads: int = setting(
        -1, "KD-tree threads per action query (-1: all cores, 0 or 1: one)", range=(-1, 256)
    )
