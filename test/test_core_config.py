"""The typed experiment configuration (cst_ros.core.config): one home of the defaults.

No ROS needed: the dataclasses, the YAML boundary and the --set overrides.
"""

import inspect

import pytest
import yaml

from cst_ros.core._validation import MAX_ROWS
from cst_ros.core.config import (
    EXPERIMENTS,
    MAX_SAMPLES,
    STATE_COUNTS,
    ExperimentConfig,
    FVIConfig,
    MappingConfig,
    TransferConfig,
    apply_overrides,
    describe,
    flatten,
    load_parameters,
    parameter_fields,
    sample_limit,
    samples_problem,
    typed_parameters,
)
from cst_ros.core.experiment import Setup
from cst_ros.core.fitted_value_iteration import FittedValueIteration, FittedValueIterationTransfer
from cst_ros.core.inter_state_mapping import InterStateMapping
from cst_ros.core.state_space import StateSpace
from cst_ros.core.tasks import system_class
from cst_ros.core.transferred_policy import TransferredPolicy


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_the_files_only_override_and_round_trip(name):
    config = ExperimentConfig.from_yaml(name)
    # every value of the file arrives as written
    flat = config.to_parameters()
    for key, value in flatten(load_parameters(name)).items():
        assert flat[key] == value, key
    assert ExperimentConfig.from_parameters(config.to_parameters()) == config
    assert ExperimentConfig.from_dict(config.to_dict()) == config
    assert config.experiment == name


def test_defaults_make_a_complete_valid_config():
    c = ExperimentConfig()
    assert (c.mapping.beta1, c.transfer.beta2, c.samples, c.gamma) == (0.9, 1.5, 1000, 0.8)
    # a system section is filled in from its constructor's defaults
    assert c.target.system["kind"] == "double_mass" and "mass2" in c.target.system
    Setup.from_config(c)  # and it builds


def test_estimator_defaults_are_the_dataclass_defaults():
    def default(cls, arg):
        return inspect.signature(cls.__init__).parameters[arg].default

    for arg in ("beta1", "scale_subspace", "use_successors", "n_neighbors"):
        assert default(InterStateMapping, arg) == getattr(MappingConfig(), arg), arg
    for arg in ("beta2", "n_neighbors"):
        assert default(TransferredPolicy, arg) == getattr(TransferConfig(), arg), arg
    for arg in ("tol", "max_iter"):
        assert default(FittedValueIteration, arg) == getattr(FVIConfig(), arg), arg
    for arg in ("rollout_length", "outer_tol", "max_outer", "sample_handling", "patience"):
        assert default(FittedValueIterationTransfer, arg) == getattr(FVIConfig(), arg), arg
    assert default(FittedValueIteration, "gamma") == ExperimentConfig().gamma


def test_every_parameter_has_a_description():
    from cst_ros.core import config as m

    for cls in (
        m.ExperimentConfig,
        m.SourceTaskConfig,
        m.TargetTaskConfig,
        m.MappingConfig,
        m.TransferConfig,
        m.FVIConfig,
        m.EvaluationConfig,
    ):
        for f in parameter_fields(cls):
            assert f.metadata["description"], (cls.__name__, f.name)
    beta1 = next(f for f in parameter_fields(MappingConfig) if f.name == "beta1")
    assert describe(beta1).endswith("[subspace units]")


@pytest.mark.parametrize(
    "change, message",
    [
        ({"mapping.beta1": 1}, "parameter 'mapping.beta1': expected float, got 1 \\(write"),
        ({"mapping.beta1": -0.5}, "parameter 'mapping.beta1': -0.5 out of range"),
        ({"fvi.stop": "never"}, "parameter 'fvi.stop': 'never' not one of"),
        ({"fvi.policy_tol": float("nan")}, "parameter 'fvi.policy_tol': expected a finite"),
        ({"target.subspace": ["x1", "q"]}, "parameter 'target.subspace': expected distinct"),
        ({"target.subspace": "x1"}, "parameter 'target.subspace': expected a list"),
        ({"source.system.mass": "heavy"}, "parameter 'source.system.mass': expected float"),
        ({"target.features": "cubic"}, "parameter 'target.features': 'cubic' not one of"),
        ({"fvi.nope": 1}, "unknown parameter\\(s\\) \\['fvi.nope'\\]"),
    ],
)
def test_bad_values_name_the_parameter(change, message):
    with pytest.raises(ValueError, match=message):
        ExperimentConfig.from_yaml("mass_spring").with_values(change)


def test_a_file_with_an_unknown_or_bad_key_is_refused_with_its_name(tmp_path):
    params = load_parameters("mass_spring")
    params["mapping"]["beta"] = 0.9  # a typo of beta1
    path = tmp_path / "typo.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    with pytest.raises(ValueError, match=f"{path}: unknown parameter\\(s\\) \\['mapping.beta'\\]"):
        ExperimentConfig.from_yaml(str(path))
    del params["mapping"]["beta"]
    params["source"]["system"]["springiness"] = 1.0
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    with pytest.raises(
        ValueError, match="single_mass has no parameter\\(s\\) \\['springiness'\\]"
    ):
        ExperimentConfig.from_yaml(str(path))


def test_a_partial_file_keeps_the_defaults(tmp_path):
    path = tmp_path / "short.yaml"
    path.write_text("/**:\n  ros__parameters:\n    samples: 300\n    mapping: {beta1: 1.2}\n")
    c = ExperimentConfig.from_yaml(str(path))
    assert (c.samples, c.mapping.beta1, c.mapping.n_neighbors) == (300, 1.2, 16)
    assert c.fvi == FVIConfig()


def test_apply_overrides_reads_values_as_ros_does():
    c = apply_overrides(
        ExperimentConfig.from_yaml("mass_spring"),
        ["fvi.tol=1e-3", "fvi.sample_handling=replace", "target.subspace=[x1, v1]"],
    )
    assert (c.fvi.tol, c.fvi.sample_handling, c.target.subspace) == (1e-3, "replace", ("x1", "v1"))
    # the grid feature sets are valid names too (the README's example)
    assert apply_overrides(c, ["target.features=rbf5"]).target.features == "rbf5"
    with pytest.raises(ValueError, match="--set: unknown parameter 'fvi.nope'"):
        apply_overrides(c, ["fvi.nope=1"])
    with pytest.raises(ValueError, match="--set: expected KEY=VALUE"):
        apply_overrides(c, ["fvi.tol"])
    with pytest.raises(ValueError, match="--set: parameter 'fvi.max_outer': expected int"):
        apply_overrides(c, ["fvi.max_outer=2.5"])


# -- the one sample limit (issue 28, F4) ----------------------------------------------------
def test_every_sample_count_has_the_one_sample_limit():
    counts = typed_parameters()
    for name in STATE_COUNTS:
        assert counts[name].metadata["range"][1] == MAX_SAMPLES, name
    # where it comes from: one message's rows, at least two per sample
    assert MAX_SAMPLES == MAX_ROWS // 2


def test_a_sample_count_beyond_a_task_s_limit_says_the_limit_and_why():
    config = ExperimentConfig.from_yaml("mass_spring")  # the double mass: 5 actions
    assert sample_limit(5) == 200_000 and sample_limit(2) == 500_000
    assert samples_problem(config.with_values({"samples": 200_000}), 3, "x", 2**60) is None
    problem = samples_problem(config.with_values({"samples": 200_001}), 3, "x", 2**60)
    assert problem.startswith("samples=200001: at most 200000 for this target task")
    assert "each of its 5 actions" in problem and "at most 1000000 rows" in problem
    # the source FVI's own samples, under the single mass's 3 actions
    problem = samples_problem(config.with_values({"source.fvi_samples": 400_000}), 3, "x", 2**60)
    assert problem.startswith("source.fvi_samples=400000: at most 333333 for this source task")


def test_a_sample_count_beyond_the_memory_says_how_many_fit():
    config = ExperimentConfig.from_yaml("mass_spring").with_values({"samples": 100_000})
    # 2 rounds (accumulate) x 6 states x (9 features + 4 dims) x 8 bytes per sample and node
    per_sample = 3 * 2 * 6 * 13 * 8
    assert samples_problem(config, 3, "the three nodes", 100_000 * per_sample) is None
    problem = samples_problem(config, 3, "the three nodes", 100_000 * per_sample - 1)
    assert problem.startswith("samples=100000: at most 99999 on this machine: the three nodes")
    one = samples_problem(config, 1, "one", 100_000 * per_sample - 1)
    assert one is None  # a third of the memory for one process


# -- a common subspace Algorithm 2 can embed (issue 28, F10) ------------------------------------
def test_an_angle_paired_with_a_position_is_refused_naming_both_and_what_works():
    config = ExperimentConfig.from_yaml("pendulum_cartpole")
    with pytest.raises(ValueError) as info:
        apply_overrides(config, ["target.subspace=[x, xdot]"])
    text = str(info.value)
    assert "parameter 'target.subspace'" in text
    assert "'theta' (an angle, rad) with the target's 'x' (not an angle, m)" in text
    assert "e.g. target.subspace: [theta, omega]" in text and "mapping.subspace: auto" in text
    # the pairing found from the transitions is not the given one: not checked
    apply_overrides(config, ["target.subspace=[x, xdot]", "mapping.subspace=auto"])
    with pytest.raises(ValueError, match="the source has 2 .* and the target 1"):
        apply_overrides(config, ["target.subspace=[theta]"])
    src, tgt = system_class("inverted_pendulum"), system_class("cartpole")
    spaces = [
        StateSpace(c.state_names, c.angle_names, s)
        for c, s in ((src, ("theta", "omega")), (tgt, ("x", "xdot")))
    ]
    with pytest.raises(
        ValueError, match="target_space: Algorithm 2 cannot pair the source's 'theta'"
    ):
        InterStateMapping(*spaces)
