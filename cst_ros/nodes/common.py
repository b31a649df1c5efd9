"""What the cst_ros nodes share: the parameters, the transition buffer, remote models.

The nodes hold no physics of their own except the simulator: every other node sees a
task through ``RemoteSystem``, a core ``System`` whose one-step integration and reward
are answered by the simulator's model RPC.  The core algorithms therefore run
unchanged inside the nodes, and a node pipeline reproduces the core library's numbers
for the same seed and parameters.
"""

import dataclasses
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from rclpy.node import Node

from cst_ros.core.config import (
    EvaluationConfig,
    ExperimentConfig,
    FVIConfig,
    GuardConfig,
    MappingConfig,
    Section,
    SourceTaskConfig,
    TargetTaskConfig,
    TransferConfig,
    setting,
)
from cst_ros.core.experiment import Setup
from cst_ros.core.features import Features
from cst_ros.core.state_space import StateSpace
from cst_ros.core.systems import System
from cst_ros.core.tasks import is_module_kind, make_system
from cst_ros.ros import messages
from cst_ros.ros.arrays import MAX_COLS, MAX_ROWS
from cst_ros.ros.params import declare_section

# Topic names, types and QoS are in cst_ros.ros.messages (the wire protocol).
RPC_TIMEOUT = 30.0  # s; a batch of 10^5 model steps stays far below it


# -- parameters of the experiment (same names as in config/*.yaml) ----------------------
# Their defaults, units, ranges and descriptions are the fields of cst_ros.core.config's
# dataclasses; cst_ros.ros.params declares them (all read-only: a run uses one value
# throughout, so a change would be accepted and silently ignored).
TASK_CONFIGS = {"source": SourceTaskConfig, "target": TargetTaskConfig}
SECTIONS = {
    "mapping": MappingConfig,
    "transfer": TransferConfig,
    "fvi": FVIConfig,
    "evaluation": EvaluationConfig,
    "guard": GuardConfig,
}
RUN_FIELDS = ("experiment", "seed", "samples", "gamma")  # ExperimentConfig's own scalars


@dataclass(frozen=True)
class RunLabel(Section):
    """The launch a node belongs to."""

    # copied into every result and diagnostics message, so `cst-ros launch` can tell its own
    # run's results from those of another launch sharing the ROS domain
    run_id: str = setting("", "id of the launch this node belongs to (label only)")


def declare_experiment(
    node: Node,
    sections: tuple[str, ...] = (),
    tasks: dict[str, tuple[str, ...]] | None = None,
    systems: dict[str, dict] | None = None,
) -> tuple[ExperimentConfig, str]:
    """Declare the experiment's parameters a node uses and return them with its run id.

    Parameters
    ----------
    sections : names of ``ExperimentConfig`` sections to declare in full (``"mapping"``,
        ``"transfer"``, ``"fvi"``, ``"evaluation"``); the others keep their defaults.
    tasks : ``{role: field names}`` of the task sections to declare, e.g.
        ``{"target": ("subspace", "features")}``.
    systems : ``{role: system dict}`` where the node hosts the system (the simulator);
        elsewhere a task's ``system`` is None: the node learns it from the task description.
    """
    check_overrides(node)
    top = declare_section(node, ExperimentConfig, names=RUN_FIELDS)
    run_id = declare_section(node, RunLabel).run_id
    parts = {name: declare_section(node, SECTIONS[name]) for name in sections}
    for role, names in (tasks or {}).items():
        system = (systems or {}).get(role)
        parts[role] = declare_section(
            node, TASK_CONFIGS[role], names=names, extra={"system": system}
        )
    for role, cls in TASK_CONFIGS.items():
        parts.setdefault(role, cls(system=None))
    return dataclasses.replace(top, **parts), run_id


# rclpy's own parameters and QoS overrides: not the typed config's
_ROS_OWN = ("use_sim_time", "start_type_description_service")
_ROS_PREFIXES = ("qos_overrides.",)


def node_option_fields() -> dict[str, list]:
    """Every parameter a cst_ros node has of its own (not the experiment's): ``{name:
    [its field in each node's options that has it]}``."""
    from dataclasses import fields

    from cst_ros.nodes import options as o

    sections = (
        o.ControllerOptions,
        o.FviOptions,
        o.MapperOptions,
        o.SimulatorOptions,
        o.TransferOptions,
        RunLabel,
    )
    out: dict[str, list] = {}
    for cls in sections:
        for f in fields(cls):
            out.setdefault(f.name, []).append(f)
    return out


def node_option_names() -> set[str]:
    """Every parameter name a cst_ros node has of its own (not the experiment's)."""
    return set(node_option_fields())


def check_overrides(node: Node, argv: Sequence[str] | None = None) -> None:
    """Refuse the parameters the node was given (a params file's entries for it, ``-p``)
    that do not fit the typed config, with one line: a name no cst_ros node has (with a
    did-you-mean; a ``<role>.system.*`` name is checked against the constructor
    parameters of that role's kind), a value of the wrong type or out of its range, and a
    ``-p`` of ``argv`` (default ``sys.argv``: the node's command line) that rcl did not
    apply because a params file gave another type (``params.shadowed_rules``).  A
    misspelt key would otherwise be ignored and the default used.  Every node gets the
    whole experiment file, so the names and values of every node count."""
    from cst_ros.core.config import given_parameters_problem
    from cst_ros.ros.params import plain, shadowed_rules

    given = {
        name: plain(p.value)
        for name, p in getattr(node, "_parameter_overrides", {}).items()  # rclpy's view
        if name not in _ROS_OWN and not name.startswith(_ROS_PREFIXES)
    }
    lost = shadowed_rules(
        sys.argv if argv is None else argv, node.get_fully_qualified_name(), given
    )
    # what the command line says counts: a -p that rcl dropped is checked as given
    problem = given_parameters_problem(
        {**given, **{name: value for name, (_, value) in lost.items()}}, node_option_fields()
    )
    if problem is None and lost:
        name, (rule, _) = next(iter(lost.items()))
        problem = (
            f"parameter '{name}': -p {rule} is not applied: rcl keeps the "
            f"{given[name]!r} a params file gave (a value of another type does not replace "
            f"it); give both as the same type"
        )
    if problem:
        raise ValueError(problem)


def declare_allowed_kinds(node: Node) -> tuple[str, ...]:
    """Declare ``<role>.system.kind`` for both tasks (where not declared yet, as the
    simulator does for its own) and return the ``package.module:Class`` kinds among them:
    the only such kinds a task description on a topic may name here
    (``messages.parse_description``; a node never imports a module because a message
    named it)."""
    from rcl_interfaces.msg import ParameterDescriptor

    kinds = []
    for role, cls in TASK_CONFIGS.items():
        name = f"{role}.system.kind"
        if not node.has_parameter(name):
            node.declare_parameter(
                name,
                cls().system["kind"],
                ParameterDescriptor(
                    name=name,
                    description=(
                        f"the {role} system kind; a task description may name a "
                        f"package.module:Class kind only if it is this one (built-in, "
                        f"gymnasium and installed entry-point kinds always)"
                    ),
                    read_only=True,
                ),
            )
        kinds.append(node.get_parameter(name).value)
    return tuple(k for k in kinds if is_module_kind(k))


def make_setup(
    config: ExperimentConfig,
    source: System | None = None,
    target: System | None = None,
    source_space: StateSpace | None = None,
    target_space: StateSpace | None = None,
) -> Setup:
    """A core ``Setup`` from a node's ``ExperimentConfig`` and remote systems or spaces.

    A task given as a ``RemoteSystem`` takes its subspace and feature set from its task
    description, a task given as a space its subspace (a node that declares them has
    checked that they agree): a node that does not declare them (mapper, transfer) never
    sees a default in their place.
    """
    systems = {"source": source, "target": target}
    spaces = {"source": source_space, "target": target_space}
    tasks = {}
    for role, system in systems.items():
        changes = {}
        if system is not None:
            d = system.describe()
            spaces[role] = system.space(d["subspace"])
            changes["features"] = d["features"]
        if spaces[role] is not None:
            changes["subspace"] = list(spaces[role].subspace)
        tasks[role] = dataclasses.replace(getattr(config, role), **changes)
    return Setup(
        dataclasses.replace(config, **tasks),
        source,
        target,
        spaces["source"],
        spaces["target"],
    )


# -- what a node receives ----------------------------------------------------------------
# A callback validates the whole message (the decoders of cst_ros.ros.messages) before it
# touches state; what fails is logged (throttled per topic, CstNode.guarded) and the node
# keeps its last good state.
MAX_EARLY_BATCHES = 1000  # batches held while their task description is missing
# Rows held beyond 2 n while waiting for a gap to close: stray publishers cannot grow a
# node's memory without bound.
SLACK_ROWS = 100_000
# Keys of batches without a first_row tag (another publisher's): after every tagged one, in
# arrival order.
UNTAGGED = 1 << 62


class TransitionBuffer:
    """One task's transition batches as they arrive, for a node that needs ``need`` rows.

    Batches are kept by their ``first_row`` tag (untagged ones after, in arrival order),
    so the rows come out in the sender's order; ``count`` is the gap-free rows held.  A
    batch that arrives before the task description waits in ``early`` (the caller decodes
    it once the task is known).  The caller holds its own lock around every call.  The one
    rule that orders transitions: the mapper's, the FVI node's (model learned) and
    ``cst-ros bag evaluate``'s.
    """

    def __init__(self, role: str, need: int):
        self.role, self.need = role, int(need)
        self.batches: dict[int, np.ndarray] = {}
        self.early: list = []
        self.count = 0

    def hold_early(self, msg: Any) -> None:
        """Keep a batch that overtook the task description; ValueError when too many wait."""
        if len(self.early) >= MAX_EARLY_BATCHES:
            raise ValueError(
                f"{MAX_EARLY_BATCHES} batches already wait for the "
                f"{self.role} task description; batch dropped"
            )
        self.early.append(msg)

    def take_early(self) -> list:
        """The batches held by ``hold_early``, in arrival order; none are kept."""
        early, self.early = self.early, []
        return early

    def add(self, rows: np.ndarray, first: int | None) -> None:
        """A decoded batch (rows, its first_row tag or None); ignored once ``full``."""
        if self.full:
            return  # enough rows: later ones are never used, so memory stays bounded
        held = sum(b.shape[0] for b in self.batches.values())
        if held + rows.shape[0] > 2 * self.need + SLACK_ROWS:
            raise ValueError(
                f"already holding {held} {self.role} rows for n={self.need} "
                f"without a gap-free sequence from first_row:0; batch dropped"
            )
        key = UNTAGGED + len(self.batches) if first is None else first
        self.batches.setdefault(key, np.array(rows))
        self.count = self._contiguous_rows()

    def _contiguous_rows(self) -> int:
        # tagged rows from row 0 up to the first gap, plus every untagged row
        n = 0
        for first in sorted(k for k in self.batches if k < UNTAGGED):
            if first != n:
                break
            n += self.batches[first].shape[0]
        return n + sum(b.shape[0] for k, b in self.batches.items() if k >= UNTAGGED)

    @property
    def full(self) -> bool:
        """Whether ``need`` gap-free rows are held."""
        return self.count >= self.need

    def rows(self) -> np.ndarray:
        """The first ``need`` rows (fewer if not full) in the sender's order: (k, 2 d + 1)."""
        if not self.batches:
            return np.empty((0, 0))
        return np.concatenate([self.batches[k] for k in sorted(self.batches)])[: self.need]

    def progress(self) -> str:
        """``"<role> <count>/<need>"`` for log lines."""
        return f"{self.role} {self.count}/{self.need}"


class RemoteSystem(System):
    """A core System whose dynamics are the simulator node's model RPC.

    ``client`` is a ``cst_ros.ros.rpc.ArrayRpcClient`` on the simulator's
    ``model/request`` -> ``model/reply``: rows [s, a] -> [s', r(s, a, s')]: the dynamics.
    The reward — R(s), or r(s, a, s') of the actual s' —, process noise, terminal states
    and the start distribution come from a local system of the description's kind and
    ``params`` (R(s) from the RPC where a description has no ``params``), built as the
    library builds it (``allow``: the ``package.module:Class``
    kinds this node's own parameters name), so that roll-outs through this system match
    the library's bit for bit.

    ``rollout_client`` (optional, on the simulator's ``rollout`` service) lets a greedy
    policy's whole roll-out run on the simulator (``rollout_greedy``): one request
    instead of one model query per step, the same states and actions.
    """

    def __init__(
        self,
        description: Mapping,
        client: Any,
        timeout: float = RPC_TIMEOUT,
        allow: tuple[str, ...] = (),
        rollout_client: Any = None,
    ):
        self.kind = description["kind"]
        self.state_names = tuple(description["state_names"])
        self.state_units = tuple(description.get("state_units", ()))
        self.angle_names = tuple(description["angle_names"])
        self.score_metric = description.get("score_metric", System.score_metric)
        self.max_episode_steps = description.get("max_episode_steps")
        self.description = description
        super().__init__(
            description["actions"],
            description["dt"],
            description.get("substeps", 1),
            description["state_low"],
            description["state_high"],
            # the simulator's noise, sampled here as the library does (the model RPC is the
            # mean model): roll-outs through this system match the library's bit for bit
            (description.get("params") or {}).get("process_noise"),
        )
        self.client, self.timeout = client, timeout
        self.rollout_client = rollout_client
        self._transition_reward = bool(description.get("transition_reward", False))
        self._terminal = bool(description.get("terminal", False))
        self._own_starts = description.get("start_states") == "own"
        # the noise (and the hard limits applied after it, the cart's track), the
        # transition reward, the terminal test and the start distribution are the
        # simulator's system's: a local one of the same kind and parameters gives them
        # the reward R(s) too where the description gives the parameters (the simulator's
        # always do); without them R(s) is asked of the simulator, as it knows its own
        self._local_reward = "params" in description
        self.local = None
        if (
            self._local_reward
            or self.noisy
            or self._transition_reward
            or self._terminal
            or self._own_starts
        ):
            self.local = make_system(
                description["kind"], allow_modules=allow, **description.get("params", {})
            )

    @property
    def state_reward(self) -> bool:
        return not self._transition_reward

    @property
    def episodic(self) -> bool:
        return self._terminal

    def add_noise(self, successors: ArrayLike, rng: np.random.Generator | None) -> np.ndarray:
        """Samples of the real system around mean successors (n, d): the simulator's noise
        and limits, drawn here from ``rng`` exactly as the library does."""
        if not self.noisy:
            return super().add_noise(successors, rng)
        return self.local.add_noise(successors, rng)

    def transition_reward(
        self, states: ArrayLike, actions: ArrayLike, next_states: ArrayLike
    ) -> np.ndarray:
        """r(s, a, s') of the task (the local system's); R(s) over the RPC for the paper's."""
        if not self._transition_reward:
            return self.reward(states)
        return self.local.transition_reward(states, actions, next_states)

    def terminal(self, states: ArrayLike) -> np.ndarray:
        """The task's terminal test (the local system's); none for the paper's tasks."""
        if not self._terminal:
            return super().terminal(states)
        return self.local.terminal(states)

    def sample_start_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """The task's evaluation start states (its own distribution, or the box's)."""
        if not self._own_starts:
            return super().sample_start_states(rng, n)
        return self.local.sample_start_states(rng, n)

    def _model(self, s, u):
        out = self.client.query(messages.encode_model_request(s, u), timeout=self.timeout)
        return messages.decode_model_reply(out)

    def dynamics(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        # the simulator's successors as they are: its system wraps its angles where it
        # does (RK4); wrapping again here changed their last bits, which a rank-deficient
        # feature set (gymnasium:CartPole-v1 under 'angle') amplified to 1e-3 in Psi
        return np.array(self._model(states, actions)[0])

    def rollout_greedy(
        self,
        policy: Any,
        starts: np.ndarray,
        steps: int,
        rewards: bool = False,
        successors: bool = False,
    ) -> tuple[np.ndarray, ...] | None:
        """A greedy policy's roll-out on this system, run by the simulator (the core's
        hook, ``policies.greedy_delegate``): ``policies.rollout``'s (states, actions), with
        ``rewards`` ``evaluation.rollout_rewards``' (rewards, first actions), with
        ``successors`` ``policies.greedy_rollout_successors``' (states, actions,
        successors).  None where it cannot be (no client, process noise — drawn here —, a
        feature map that is not a named set, a reply too large): the core then steps it
        itself."""
        n = starts.shape[0]
        if (
            self.rollout_client is None
            or self.noisy
            or not isinstance(policy.features, Features)
            or (steps + 2) * n > MAX_ROWS
            or (rewards and n > MAX_COLS)
            or (successors and (self.n_actions + 1) * self.state_dim + 2 > MAX_COLS)
        ):
            return None
        rows, tags = messages.encode_rollout_request(
            starts, steps, policy.features.kind, policy.psi, policy.gamma, rewards, successors
        )
        if rewards:
            out = self.rollout_client.query(rows, self.timeout, tags, reply_rows=steps + 2)
            return messages.decode_rollout_rewards(out)
        out = self.rollout_client.query(rows, self.timeout, tags, reply_rows=(steps + 1) * n)
        if successors:
            return messages.decode_rollout_samples(out, n, steps, self.n_actions, self.state_dim)
        return messages.decode_rollout_reply(out, n, steps)

    def reward(self, states: ArrayLike) -> np.ndarray:
        if self._transition_reward:
            raise ValueError(f"{self.kind}: the reward is r(s, a, s'), not R(s) of a state alone")
        if self._local_reward:
            # R(s) is a function of the state alone, the same code as the simulator's:
            # asking the simulator sent every evaluated state over the wire (a bag's bulk)
            return self.local.reward(states)
        s = np.asarray(states, dtype=np.float64)
        # the action must still be one of A, which the model RPC insists on (the
        # cart-pole's A = {-10, 10} has no 0)
        return np.array(self._model(s, np.full(s.shape[0], self.actions[0]))[1])

    def describe(self) -> dict:
        return dict(self.description)


class RemotePolicy:
    """A policy answered by the transfer node: states (n, d) -> actions (n,)."""

    def __init__(self, client: Any, timeout: float = RPC_TIMEOUT):
        self.client, self.timeout = client, timeout

    def predict(self, states: ArrayLike) -> np.ndarray:
        return self.client.query(np.asarray(states, dtype=np.float64), timeout=self.timeout)[:, 0]
