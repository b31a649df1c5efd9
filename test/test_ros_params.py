"""Parameters declared from config dataclasses, their validation on a node, and the
ros__parameters YAML reader.

The YAML and dataclass tests need no rclpy; the node tests skip without it.
"""

import math
import textwrap
from dataclasses import dataclass, fields, replace

import pytest

from cst_ros.core.config import Section, check_value, section, setting
from cst_ros.ros.params import load_param_file

try:
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from cst_ros.ros.node import CstNode

    _NO_RCLPY = None
except ImportError as exc:  # pragma: no cover - depends on the machine
    _NO_RCLPY = f"rclpy cannot be imported: {exc}"

needs_rclpy = pytest.mark.skipif(_NO_RCLPY is not None, reason=_NO_RCLPY or "")


@dataclass(frozen=True)
class Model(Section):
    PREFIX = "model."
    gamma: float = setting(0.99, "discount", range=(0.0, 1.0), read_only=False)


@dataclass(frozen=True)
class Specs(Section):
    rate_hz: float = setting(50.0, "publish rate", unit="Hz", range=(1.0, 1000.0), read_only=False)
    horizon: int = setting(100, "steps per episode", range=(1, 10_000), read_only=False)
    task: str = setting("cartpole", "task name", choices=("cartpole", "pendulum"), read_only=False)
    gains: tuple = setting((1.0, 2.0), "feedback gains", range=(0.0, 10.0), read_only=False)
    frame: str = setting("world", "frame id", read_only=True)
    model: Model = section(Model)
    verbose: bool = setting(False, "log more", read_only=False)


SPECS = {f.name: f for f in fields(Specs)}


def check(name, value):
    f = SPECS[name]
    return check_value(name, value, f.metadata, f.default)


def declare_all(node):
    from cst_ros.ros.params import declare_section

    specs = declare_section(node, Specs)
    return replace(specs, model=declare_section(node, Model)).to_parameters()


def write(tmp_path, text, name="params.yaml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


# -- YAML ---------------------------------------------------------------------


def test_load_flattens_nested_names_and_reads_rcl_floats(tmp_path):
    path = write(
        tmp_path,
        """
        /**:
          ros__parameters:
            rate_hz: 20.0
            tol: 1e-6
            model:
              gamma: 0.9
              layers: [64, 64]
        """,
    )
    assert load_param_file(path) == {
        "rate_hz": 20.0,
        "tol": 1e-6,
        "model.gamma": 0.9,
        "model.layers": [64, 64],
    }


def test_load_selects_node_entries_in_file_order(tmp_path):
    path = write(
        tmp_path,
        """
        /**:
          ros__parameters:
            rate_hz: 20.0
            horizon: 10
        /target/mapper:
          ros__parameters:
            horizon: 30
        target:
          transfer:
            ros__parameters:
              horizon: 40
        /*/mapper:
          ros__parameters:
            task: pendulum
        mapper:
          ros__parameters:
            horizon: 99
        """,
    )
    assert load_param_file(path, "/target/mapper") == {
        "rate_hz": 20.0,
        "horizon": 30,
        "task": "pendulum",
    }
    assert load_param_file(path, "/target/transfer") == {"rate_hz": 20.0, "horizon": 40}
    # A plain name is the root namespace, as in rcl: only '/**' and 'mapper:' match.
    assert load_param_file(path, "mapper") == {"rate_hz": 20.0, "horizon": 99}


def test_load_without_node_rejects_conflicts(tmp_path):
    path = write(
        tmp_path,
        """
        a:
          ros__parameters: {x: 1}
        b:
          ros__parameters: {x: 2}
        """,
    )
    with pytest.raises(ValueError, match="'x' is 1 for '/a' but 2 for '/b'; pass node="):
        load_param_file(path)
    assert load_param_file(path, "b") == {"x": 2}


@pytest.mark.parametrize(
    "text, message",
    [
        ("/**:\n  rate_hz: 1.0\n", "should map to 'ros__parameters:'"),
        ("/**:\n  ros__parameters: [1, 2]\n", "'/\\*\\*/ros__parameters' should be a mapping"),
        ("- 1\n- 2\n", "expected a mapping of node names"),
        ("/**:\n  ros__parameters: {a: 1}\n  extra: {}\n", "unexpected keys \\['extra'\\]"),
    ],
)
def test_load_reports_bad_structure(tmp_path, text, message):
    with pytest.raises(ValueError, match=message):
        load_param_file(write(tmp_path, text))


def test_load_does_not_need_rclpy(tmp_path):
    import subprocess
    import sys

    path = write(tmp_path, "/**:\n  ros__parameters: {a: 1}\n")
    code = (
        'import sys; sys.modules["rclpy"] = None\n'
        "from cst_ros.ros.params import load_param_file\n"
        f'assert load_param_file({str(path)!r}) == {{"a": 1}}\n'
    )
    subprocess.run(
        [sys.executable, "-c", code],
        check=True,
        timeout=30,
        cwd=str(__import__("pathlib").Path(__file__).resolve().parents[1]),
    )


# -- config dataclasses ------------------------------------------------------


def test_spec_check():
    assert check("rate_hz", 10.0) is None
    assert "out of range [1.0, 1000.0]" in check("rate_hz", 0.5)
    assert "expected float, got 5" in check("rate_hz", 5)
    assert "finite" in check("rate_hz", math.nan)
    assert "not one of ['cartpole', 'pendulum']" in check("task", "acrobot")
    assert "11.0 out of range" in check("gains", [1.0, 11.0])
    assert "expected a list" in check("gains", 1.0)
    assert "expected bool" in check("verbose", 1)


def test_dataclass_validates_on_construction():
    assert Specs().rate_hz == 50.0 and Specs(gains=[3.0, 4.0]).gains == (3.0, 4.0)
    with pytest.raises(ValueError, match="parameter 'rate_hz': 0.5 out of range"):
        Specs(rate_hz=0.5)
    with pytest.raises(ValueError, match="parameter 'model.gamma': 2.0 out of range"):
        Specs.from_dict({"model": {"gamma": 2.0}})
    with pytest.raises(ValueError, match="unknown parameter\\(s\\) \\['model.beta'\\]"):
        Specs.from_dict({"model": {"beta": 2.0}})
    assert Specs.from_parameters({"model.gamma": 0.5}).model.gamma == 0.5


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(default="x", range=(0, 1)), "range needs an int or float"),
        (dict(default=1.0, choices=("x",)), "choices need a str"),
        (dict(default=5.0, range=(0.0, 1.0)), "default: .*out of range"),
        (dict(default=()), "empty list default has no type"),
        (dict(default=1.0, range=(2.0, 1.0)), "is empty"),
    ],
)
def test_spec_rejects_bad_definitions(kwargs, message):
    with pytest.raises(ValueError, match=message):
        setting(description="a", **kwargs)


# -- on a node ----------------------------------------------------------------


@pytest.fixture
def make_node():
    made = []

    def make(cli_args=()):
        context = Context()
        rclpy.init(args=[], context=context)
        node = CstNode(
            "params_test",
            context=context,
            cli_args=["--ros-args", *cli_args] if cli_args else None,
        )
        made.append((node, context))
        return node

    yield make
    for node, context in made:
        node.destroy_node()
        context.try_shutdown()


@needs_rclpy
def test_declare_params_values_and_descriptors(make_node):
    node = make_node(["-p", "rate_hz:=25.0", "-p", "model.gamma:=0.5"])
    values = declare_all(node)
    assert values == {
        "rate_hz": 25.0,
        "horizon": 100,
        "task": "cartpole",
        "gains": [1.0, 2.0],
        "frame": "world",
        "model.gamma": 0.5,
        "verbose": False,
    }
    rate = node.describe_parameter("rate_hz")
    assert (rate.floating_point_range[0].from_value, rate.floating_point_range[0].to_value) == (
        1.0,
        1000.0,
    )
    assert node.describe_parameter("horizon").integer_range[0].to_value == 10_000
    assert node.describe_parameter("frame").read_only
    assert "one of: cartpole, pendulum" in node.describe_parameter("task").description


@needs_rclpy
@pytest.mark.parametrize(
    "override, message",
    [
        ("rate_hz:=5000.0", "rate_hz"),
        ("task:=acrobot", "not one of \\['cartpole', 'pendulum'\\]"),
        ("gains:=[1.0,20.0]", "20.0 out of range"),
        ("horizon:=2.5", "horizon"),
    ],
)
def test_declare_params_rejects_bad_start_values(make_node, override, message):
    with pytest.raises(ValueError, match=message):
        declare_all(make_node(["-p", override]))


@needs_rclpy
def test_later_changes_are_validated_and_logged(make_node, capfd):
    node = make_node()
    declare_all(node)

    def set_one(name, value):
        return node.set_parameters([Parameter(name, value=value)])[0]

    cases = [
        ("rate_hz", 0.5, "out of range"),
        ("horizon", 0, "out of range"),
        ("task", "acrobot", "not one of"),
        ("gains", [1.0, -1.0], "out of range"),
        ("frame", "map", "read-only"),
        ("rate_hz", math.inf, "out of range"),
        ("model.gamma", "high", "type"),
    ]
    for name, value, reason in cases:
        result = set_one(name, value)
        assert not result.successful, (name, value)
        assert reason in result.reason, (name, value, result.reason)
    assert node.get_parameter("rate_hz").value == 50.0
    assert set_one("rate_hz", 200.0).successful
    assert set_one("task", "pendulum").successful
    assert node.get_parameter("rate_hz").value == 200.0
    err = capfd.readouterr().err
    assert "rejected parameter change: parameter 'task': 'acrobot' not one of" in err
    assert "rejected parameter change: parameter 'frame' is read-only" in err
    assert "parameter 'horizon': 0 out of range [1, 10000]" in err


@needs_rclpy
def test_a_node_setup_takes_subspace_and_features_from_the_task_descriptions():
    # The transfer node declares neither subspace: its Setup must not carry the defaults
    # (x1, v1 of the mass-spring) for a pendulum -> cart-pole run.
    from cst_ros.core.config import ExperimentConfig
    from cst_ros.core.tasks import make_system
    from cst_ros.nodes.common import make_setup

    class Described:
        def __init__(self, system, subspace, features):
            self.system, self.extra = system, {"subspace": subspace, "features": features}

        def describe(self):
            return {**self.system.describe(), **self.extra}

        def space(self, names):
            return self.system.space(names)

    config = ExperimentConfig.from_yaml("pendulum_cartpole")
    source = Described(make_system(**config.source.system), ["theta", "omega"], "angle")
    target = Described(make_system(**config.target.system), ["theta", "omega"], "squashed4")
    node_config = ExperimentConfig(
        source=type(config.source)(system=None), target=type(config.target)(system=None)
    )
    setup = make_setup(node_config, source=source, target=target)
    assert setup.config.source.subspace == ("theta", "omega")
    assert setup.config.target.features == "squashed4"
    assert list(setup.target_space.subspace) == ["theta", "omega"]


@needs_rclpy
def test_the_launch_graph_passes_only_declared_valid_node_parameters():
    from cst_ros.core.config import parameter_fields
    from cst_ros.launch.graph import GRAPH
    from cst_ros.nodes.fvi_node import FviOptions
    from cst_ros.nodes.mapper_node import MapperOptions
    from cst_ros.nodes.simulator_node import SimulatorOptions
    from cst_ros.nodes.transfer_node import TransferOptions

    options = {
        "simulator_node": SimulatorOptions,
        "mapper_node": MapperOptions,
        "fvi_node": FviOptions,
        "transfer_node": TransferOptions,
    }
    for _, module, _, _, extra in GRAPH:
        cls = options[module]
        assert set(extra) <= {f.name for f in parameter_fields(cls)}, (module, extra)
        cls(**extra)  # valid values (e.g. a mode among the choices)
        if "autostart" in cls.__dataclass_fields__:  # what the launch adds when it records
            cls(**extra, autostart=False)


# -- what rcl makes of -p (issue 28, F2) ---------------------------------------------------
RULE_TEXTS = [
    "1.0", "heavy", "3", "-3", "+4", "0", "00", "010", "09", "0x10", "0X1F", "1_0", "1e3",
    "1E5", "2.5e-3", "1.", "-.5", ".inf", "-.Inf", ".nan", "inf", "Infinity", "nan", "1e400",
    "1e-400", "5e-324", "9223372036854775807", "9223372036854775808", "true", "y", "Yes",
    "off", "'3'", '"true"', "1e", "0x", "abc def", "2026-12-24", "[3, 4]", "[1.0, 2.0]",
    "[a, b]", "[true, false]", "['x']",
]  # fmt: skip


@needs_rclpy
def test_a_p_value_is_typed_as_rcl_types_it():
    # rclpy's own overrides are the oracle: the same text, the same type and value
    from cst_ros.ros.params import plain, rcl_value

    context = Context()
    args = ["x", "--ros-args"]
    for i, text in enumerate(RULE_TEXTS):
        args += ["-p", f"p{i}:={text}"]
    rclpy.init(args=args, context=context)
    try:
        node = rclpy.create_node("x", context=context)
        for i, text in enumerate(RULE_TEXTS):
            got, mine = plain(node._parameter_overrides[f"p{i}"].value), rcl_value(text)
            assert type(got) is type(mine) and (got == mine or got != got), (text, got, mine)
            if isinstance(got, list):
                assert [type(v) for v in got] == [type(v) for v in mine], text
        node.destroy_node()
    finally:
        context.try_shutdown()


@needs_rclpy
def test_a_p_of_another_type_than_the_params_file_s_is_found(tmp_path):
    # rcl keeps the file's double and drops the string without a word: found here
    from cst_ros.ros.params import plain, shadowed_rules

    path = tmp_path / "p.yaml"
    path.write_text("/**:\n  ros__parameters:\n    mass2: 1.0\n    gain: 2.0\n    n: 3\n")
    argv = ["x", "--ros-args", "-r", "__ns:=/t", "--params-file", str(path)]
    argv += ["-p", "mass2:=heavy", "-p", "gain:=3.0", "-p", "n:=4.5", "-p", "other:n:=7"]
    context = Context()
    rclpy.init(args=argv, context=context)
    try:
        node = rclpy.create_node("x", context=context)
        given = {k: plain(p.value) for k, p in node._parameter_overrides.items()}
        fqn = node.get_fully_qualified_name()
        node.destroy_node()
    finally:
        context.try_shutdown()
    assert given == {"mass2": 1.0, "gain": 3.0, "n": 3}  # what rcl made of it
    assert shadowed_rules(argv, fqn, given) == {
        "mass2": ("mass2:=heavy", "heavy"),
        "n": ("n:=4.5", 4.5),
    }


@pytest.mark.parametrize(
    "given, needle",
    [
        ({"target.system.mas1": 2.0}, "did you mean 'target.system.mass1'"),
        ({"target.system.mass2": "heavy"}, "'target.system.mass2': expected float"),
        ({"source.system.goal_reward": 1}, "'source.system.goal_reward': expected float"),
        # the names are those of the kind the parameters name
        (
            {"target.system.kind": "cartpole", "target.system.mass1": 1.0},
            "['target.system.mass1']",
        ),
        ({"target.system.kind": "no_such"}, "'target.system.kind': unknown system kind"),
        ({"fvi.max_iter": 0}, "'fvi.max_iter': 0 out of range"),
        ({"batch_size": 0}, "'batch_size': 0 out of range"),
        ({"role": "middle"}, "'role': 'middle' not one of"),
    ],
)
@needs_rclpy
def test_parameters_a_node_is_given_are_checked_against_the_typed_config(given, needle):
    from cst_ros.core.config import given_parameters_problem
    from cst_ros.nodes.common import node_option_fields

    problem = given_parameters_problem(given, node_option_fields())
    assert problem is not None and needle in problem, problem
    ok = {"target.system.kind": "cartpole", "target.system.pole_mass": 0.2, "autostart": False}
    assert given_parameters_problem(ok, node_option_fields()) is None


@needs_rclpy
def test_the_nodes_descriptors_hold_the_one_sample_limit():
    # issue 28, F4: the nodes' ranges were [0, 10^8] and [1, 10^7]
    from cst_ros.core.config import MAX_SAMPLES, ExperimentConfig
    from cst_ros.nodes.options import MapperOptions, SimulatorOptions
    from cst_ros.ros.params import descriptor

    chosen = [
        (ExperimentConfig, "samples"),
        (MapperOptions, "n_source"),
        (MapperOptions, "n_target"),
        (SimulatorOptions, "n_transitions"),
    ]
    for cls, name in chosen:
        f = {f.name: f for f in fields(cls)}[name]
        assert descriptor(name, f).integer_range[0].to_value == MAX_SAMPLES, name
