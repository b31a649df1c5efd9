"""Task kinds beyond the built-ins: ``package.module:Class``, entry points, the contract check.

The plugins here are written into a temporary folder as real modules, so resolving them
goes through the same import as a user's package.
"""

import json
import sys
import textwrap

import numpy as np
import pytest

from cst_ros.core import tasks
from cst_ros.core.config import ExperimentConfig, apply_overrides
from cst_ros.core.experiment import run_seed
from cst_ros.core.systems import System

GOOD = '''
import numpy as np
from cst_ros.core.systems import System


class Line(System):
    """x' = x + u dt on [0, 10], reward 1 at the far end."""

    state_names = ("x", "v")
    state_units = ("m", "m/s")
    joints = (("slider", "x", "v"),)
    actuated_joint = "slider"

    def __init__(self, gain: float = 1.0, actions=(-1.0, 1.0), dt=0.5, substeps=1,
                 state_low=(0.0, -1.0), state_high=(10.0, 1.0), process_noise=(0.0, 0.0)):
        super().__init__(actions, dt, substeps, state_low, state_high, process_noise)
        self.gain = gain

    def derivatives(self, x, u):
        return np.stack([x[1], self.gain * u - x[1]])

    def reward(self, states):
        return np.where(np.asarray(states)[:, 0] >= 9.0, 1.0, 0.0)


NOT_A_CLASS = 3


def factory():
    return Line()


class NoReward(Line):
    reward = System.reward


class Uncallable(Line):
    reward = 5


class WrongUnits(Line):
    state_units = ("m",)


class WrongBox(Line):
    state_names = ("x", "v", "w")


class NoDefault(Line):
    def __init__(self, gain):
        super().__init__(gain)


class Forgets(Line):
    def __init__(self, colour: float = 1.0):
        super().__init__()
'''


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """A module ``cst_test_plugin_<n>`` with the classes above, importable."""
    name = f"cst_test_plugin_{abs(hash(str(tmp_path))) % 10**8}"
    (tmp_path / f"{name}.py").write_text(textwrap.dedent(GOOD))
    (tmp_path / f"{name}_broken.py").write_text("import a_module_that_does_not_exist\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name
    sys.modules.pop(name, None)


def test_a_module_class_is_a_kind_its_parameters_are_the_system_parameters(plugin):
    kind = f"{plugin}:Line"
    assert tasks.system_defaults(kind)["gain"] == 1.0
    system = tasks.make_system(kind, gain=2.0)
    assert system.kind == kind and system.gain == 2.0
    assert tasks.make_system(kind, **system.params()).params() == system.params()
    config = ExperimentConfig.from_dict(
        {
            "source": {"subspace": ["x1"]},  # Algorithm 2 pairs the subspaces in order
            "target": {"system": {"kind": kind, "gain": 0.5}, "subspace": ["x"]},
        }
    )
    assert config.target.system["gain"] == 0.5 and config.target.system["dt"] == 0.5
    with pytest.raises(ValueError, match=r"has no parameter\(s\) \['colour'\]"):
        ExperimentConfig.from_dict({"target": {"system": {"kind": kind, "colour": 1.0}}})
    with pytest.raises(ValueError, match="target.system.gain': expected float"):
        ExperimentConfig.from_dict({"target": {"system": {"kind": kind, "gain": "high"}}})


@pytest.mark.parametrize(
    "attr, reason",
    [
        ("NoReward", "reward: implements neither reward"),
        ("Uncallable", "reward: is not callable"),
        ("WrongUnits", r"state_units: expected 2 strings .* got \('m',\)"),
        ("WrongBox", "state_low: expected length 3, got 2"),
        ("NoDefault", "constructor parameter 'gain' has no default"),
        ("Forgets", "params\\(\\): .* no attribute 'colour'"),
        ("NOT_A_CLASS", "is int, not a subclass of cst_ros.core.systems.System"),
        ("factory", "is function, not a subclass"),
        ("Missing", "module cst_test_plugin_\\d+ has no attribute 'Missing'"),
    ],
)
def test_a_plugin_that_breaks_the_contract_gets_one_clear_error(plugin, attr, reason):
    with pytest.raises(ValueError, match=reason) as err:
        tasks.system_class(f"{plugin}:{attr}")
    assert "\n" not in str(err.value)
    assert "docs/tasks.md" in str(err.value) or attr in ("Missing",)


def test_an_import_error_inside_the_plugin_is_one_line(plugin):
    with pytest.raises(ValueError) as err:
        tasks.system_class(f"{plugin}_broken:Anything")
    assert str(err.value) == (
        f"system kind '{plugin}_broken:Anything': importing {plugin}_broken failed: "
        f"ModuleNotFoundError: No module named 'a_module_that_does_not_exist'"
    )


def test_an_unknown_kind_names_what_is_known():
    with pytest.raises(ValueError, match="unknown system kind 'triple_mass'; expected one of"):
        tasks.system_class("triple_mass")
    with pytest.raises(ValueError, match="unknown system kind"):
        ExperimentConfig.from_dict({"target": {"system": {"kind": "triple_mass"}}})


def test_a_module_kind_is_imported_only_where_the_caller_allows_it(plugin):
    kind = f"{plugin}:Line"
    assert tasks.kind_allowed(kind, ()) is not None
    with pytest.raises(ValueError, match="names a module to import"):
        tasks.system_class(kind, allow_modules=())
    assert plugin not in sys.modules  # refused before any import
    with pytest.raises(ValueError, match="names a module to import"):
        tasks.system_class("os:system", allow_modules=(kind,))
    assert tasks.system_class(kind, allow_modules=(kind,)).__name__ == "Line"
    # resolved once (and cached) does not make it allowed for the next caller
    with pytest.raises(ValueError, match="names a module to import"):
        tasks.system_class(kind, allow_modules=())


def test_a_task_description_on_a_topic_never_imports_the_module_it_names(plugin):
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    from cst_ros.ros.messages import parse_description

    kind = f"{plugin}:Line"
    d = tasks.make_system(kind).describe()
    d.update(role="target", subspace=["x"], features="quadratic")
    sys.modules.pop(plugin, None)
    for k in (kind, "os:system", "subprocess:Popen"):
        with pytest.raises(ValueError, match="'kind': .* names a module to import"):
            parse_description(json.dumps(dict(d, kind=k)), "target")
    assert plugin not in sys.modules
    assert parse_description(json.dumps(d), "target", allow=(kind,))["kind"] == kind


def test_an_entry_point_names_a_kind(plugin, monkeypatch):
    monkeypatch.setattr(tasks, "entry_point_kinds", lambda: {"line_task": f"{plugin}:Line"})
    assert tasks.kind_allowed("line_task") is None
    system = tasks.make_system("line_task", allow_modules=())
    assert system.kind == "line_task" and type(system).__name__ == "Line"
    assert "line_task" in tasks.known_kinds()


def test_a_plugin_runs_through_the_library(plugin):
    # a task the paper never had, as source and target of a (tiny) experiment
    kind = f"{plugin}:Line"
    config = apply_overrides(
        ExperimentConfig.from_dict(
            {
                "experiment": "line",
                "source": {"system": {"kind": kind}, "subspace": ["x", "v"], "fvi_samples": 200},
                "target": {"system": {"kind": kind, "gain": 2.0}, "subspace": ["x", "v"]},
                "evaluation": {"n_starts": 50, "monitor_starts": 20, "horizon": 20},
                "fvi": {"max_outer": 3},
            }
        ),
        [],
    )
    rows = run_seed(config, 0, [200], arms=("transfer", "no_transfer"))
    assert [r["arm"] for r in rows] == ["transfer", "no_transfer"]
    assert all(np.isfinite(r["alg4_final_reward"]) for r in rows)


def test_the_contract_in_code_is_the_system_base_class():
    # every built-in meets it (system_class trusts them: this is their check), and the
    # base class alone does not
    for kind in ("single_mass", "double_mass", "inverted_pendulum", "cartpole"):
        tasks.check_task_class(tasks.system_class(kind), kind)
    with pytest.raises(ValueError, match="state_names: expected distinct non-empty strings"):
        tasks.check_task_class(System)
