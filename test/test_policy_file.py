"""Policy files (cst_ros.core.policy_file): exact round trip, validation on load, the task
check, and a policy built from a file acting as the controller's from the graph's messages."""

import json
import os

import numpy as np
import pytest

from cst_ros.core import policy_file as pf
from cst_ros.core.config import ExperimentConfig
from cst_ros.core.experiment import transferred_policy
from cst_ros.core.features import Features
from cst_ros.core.policies import GreedyPolicy
from cst_ros.core.tasks import make_system

ARM = "/target/fvi_transfer"


def task_of(experiment):
    """The target system of an experiment and its description as its simulator sends it."""
    config = ExperimentConfig.from_yaml(experiment)
    system = make_system(**config.target.system)
    desc = system.describe()
    desc.update(
        role="target",
        subspace=list(config.target.subspace),
        features=config.target.features,
        seed=3,
        samples=400,
        transitions=400,
    )
    return config, system, desc


def pairs(system, m, seed=1):
    rng = np.random.default_rng(seed)
    return system.sample_states(rng, m), system.actions[rng.integers(system.n_actions, size=m)]


def random_psi(config, system, seed=2):
    n = Features.for_system(config.target.features, system).n_features
    return np.random.default_rng(seed).normal(size=n)


# the paper's two, and a gymnasium target (a transition reward and terminal states: gamma)
@pytest.fixture(params=["mass_spring", "pendulum_cartpole", "pendulum_gym_cartpole"])
def experiment(request):
    return task_of(request.param)


def test_a_policy_from_a_file_acts_as_the_controllers_bit_for_bit(experiment, tmp_path):
    config, system, desc = experiment
    S, a = pairs(system, 300)
    psi = random_psi(config, system)
    # what controller_node builds from /pi_tr's pairs and from <node>/psi
    graph = {
        "pi_tr": transferred_policy(config).fit_pairs(S, a, system.actions, system.space()),
        "greedy": GreedyPolicy(
            system, Features.for_system(config.target.features, system), psi, config.gamma
        ),
    }
    files = {
        "pi_tr": pf.from_pi_tr(transferred_policy(config), S, a, desc),
        "greedy": pf.from_psi(ARM, config.target.features, psi, config.gamma, desc),
    }
    queries = system.sample_states(np.random.default_rng(7), 2000)
    queries[:5] = S[:5]  # the training states themselves too
    for kind, policy_file in files.items():
        path = tmp_path / f"{kind}.json"
        pf.save_policy(path, policy_file)
        built = pf.build_policy(pf.load_policy(path), make_system(**config.target.system))
        ours, theirs = built.predict(queries), graph[kind].predict(queries)
        assert ours.tobytes() == theirs.tobytes(), kind
        assert np.unique(theirs).size > 1, kind  # a test that could fail: not one action


def test_every_float_reads_back_bit_for_bit(tmp_path):
    config, system, desc = task_of("mass_spring")
    S, a = pairs(system, 50)
    S[0] = [-0.0, 5e-324, -5e-324, 0.0]  # negative zero, the smallest subnormals
    S[1] = [0.1 + 0.2, np.nextafter(1.0, 2.0), 1 / 3, np.pi]
    S[2] = [-1e6, 1e6, 2.0**-1022, -123456.789012345678]
    policy_file = pf.from_pi_tr(
        transferred_policy(config), S, a, desc, {"run_id": "r", "score": 0.1 + 0.7}
    )
    path = tmp_path / "p.json"
    pf.save_policy(path, policy_file)
    back = pf.load_policy(path)
    assert back == policy_file
    assert back.arrays["states"].tobytes() == S.tobytes()
    assert back.arrays["actions"].tobytes() == a.tobytes()
    assert back.provenance["score"] == 0.1 + 0.7
    assert back.params == pf.pi_tr_params(transferred_policy(config))
    assert json.loads(path.read_text())["version"] == pf.VERSION
    with pytest.raises(ValueError, match="read-only"):
        back.arrays["states"][0, 0] = 1.0


def test_the_task_check_refuses_another_task_in_one_line(tmp_path):
    config, system, desc = task_of("mass_spring")
    policy_file = pf.from_psi(ARM, config.target.features, random_psi(config, system), 0.8, desc)
    path = tmp_path / "p.json"
    pf.save_policy(path, policy_file)
    loaded = pf.load_policy(path)
    pf.check_task(loaded, system)
    # process noise does not change what either policy does: the same task
    pf.check_task(loaded, make_system("double_mass", process_noise=[0.01, 0.0, 0.0, 0.0]))
    with pytest.raises(ValueError) as err:
        pf.build_policy(loaded, make_system("double_mass", mass2=2.0))
    text = str(err.value)
    assert "\n" not in text
    assert text.startswith(f"policy file {path} (fvi:{ARM}) was made for task double_mass (x1, v1")
    assert "params.mass2: 1.0 != 2.0" in text
    with pytest.raises(ValueError, match=r"not for cartpole \(theta.*kind: 'double_mass' !="):
        pf.check_task(loaded, make_system("cartpole"))


def good_file(tmp_path):
    config, system, desc = task_of("mass_spring")
    S, a = pairs(system, 20)
    path = tmp_path / "p.json"
    pf.save_policy(path, pf.from_pi_tr(transferred_policy(config), S, a, desc))
    return path, json.loads(path.read_text())


def set_path(data, dotted, value):
    *head, last = dotted.split(".")
    for h in head:
        data = data[int(h)] if isinstance(data, list) else data[h]
    if value is KeyError:
        del data[last]
    elif isinstance(data, list):
        data[int(last)] = value
    else:
        data[last] = value


@pytest.mark.parametrize(
    "dotted, value, message",
    [
        ("format", "other", r"not a cst_ros policy file \(format 'other'"),
        ("version", 2, "version 2 is not supported: this cst_ros reads version 1"),
        ("version", True, "version true is not supported"),
        ("provenance", KeyError, r"missing fields \['provenance'\]"),
        ("extra", 1, r"unknown fields \['extra'\]"),
        ("kind", "lwr", "kind must be one of"),
        ("name", "best", "name: a pi_tr policy is named 'pi_tr'"),
        ("task.state_low", [0.0], "task: task description: 'state_low' has 1 entries"),
        ("task.kind", "no_such_task", "task: .*unknown system kind 'no_such_task'"),
        ("task.params", KeyError, "task: 'params'"),
        ("params.beta2", -1.0, "params.beta2"),
        ("params.n_neighbors", 2.5, "params.n_neighbors must be an integer"),
        ("params.gamma", 0.9, r"params of a pi_tr policy: unknown \['gamma'\]"),
        ("arrays.states.0.1", "1.0", "arrays.states: every entry must be a number"),
        ("arrays.states.0.1", True, "arrays.states: every entry must be a number"),
        ("arrays.states.0", [1.0], r"arrays.states: expected a 2-D array of numbers, got 1-D"),
        ("arrays.states.0.1", 1e7, "arrays.states: exceeds the magnitude bound"),
        ("arrays.states.0.1", 10**400, "arrays.states: exceeds the magnitude bound"),
        ("arrays.actions.3", 7.0, r"arrays.actions: 1 value\(s\) not in the task's action set"),
        ("arrays.actions", [0.0], "arrays.actions: expected 20 values, got 1"),
        ("arrays.psi", [1.0], "arrays of a pi_tr policy must be"),
        ("provenance.score", "high", "provenance.score must be a finite number or null"),
    ],
)
def test_a_bad_file_is_refused_naming_the_field(tmp_path, dotted, value, message):
    path, data = good_file(tmp_path)
    set_path(data, dotted, value)
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=message) as err:
        pf.load_policy(path)
    assert str(err.value).startswith(f"policy file {path}: ")
    assert "\n" not in str(err.value)


def test_a_greedy_file_checks_its_features_and_psi(tmp_path):
    config, system, desc = task_of("pendulum_cartpole")
    psi = random_psi(config, system)
    path = tmp_path / "g.json"
    pf.save_policy(path, pf.from_psi(ARM, "squashed4", psi, 0.8, desc))
    data = json.loads(path.read_text())
    for dotted, value, message in [
        ("arrays.psi", psi[:-1].tolist(), f"expected {psi.size} weights .*got {psi.size - 1}"),
        ("params.features", "cubic", "params.features: not a feature set: 'cubic'"),
        ("params.gamma", 1.0, r"params.gamma must be a number in \[0, 1\)"),
        ("name", "pi_tr", "name: a greedy policy is named 'fvi:<node>'"),
    ]:
        bad = json.loads(json.dumps(data))
        set_path(bad, dotted, value)
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=message):
            pf.load_policy(path)


def test_nan_truncation_and_other_files_are_one_line(tmp_path):
    path, data = good_file(tmp_path)
    text = path.read_text()
    cases = {
        "nan": text.replace(json.dumps(data["arrays"]["states"][0][0]), "NaN", 1),
        "cut": text[: len(text) // 2],
        "list": "[1, 2]",
        "binary": "\udcff",
        "deep": "[" * 100_000 + "]" * 100_000,
    }
    messages = {
        "nan": "NaN is not a JSON number",
        "cut": "not valid JSON at line .*the file ends early: truncated",
        "list": r"not a cst_ros policy file \(format 'list'",
        "binary": "not UTF-8 text",
        "deep": "nested too deeply",
    }
    for name, body in cases.items():
        bad = tmp_path / f"{name}.json"
        bad.write_bytes(body.encode("utf-8", "surrogateescape"))
        with pytest.raises(ValueError, match=messages[name]):
            pf.load_policy(bad)
    with pytest.raises(ValueError, match="cannot read it"):
        pf.load_policy(tmp_path / "absent.json")


def test_a_module_kind_in_a_file_is_not_imported_unless_allowed(tmp_path, monkeypatch):
    path, data = good_file(tmp_path)
    (tmp_path / "planted.py").write_text("raise SystemExit('imported')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    data["task"]["kind"] = "planted:Task"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="names a module to import"):
        pf.load_policy(path)
    assert "planted" not in __import__("sys").modules


def test_the_write_is_atomic(tmp_path, monkeypatch):
    path, _ = good_file(tmp_path)
    before = path.read_bytes()
    config, system, desc = task_of("mass_spring")
    other = pf.from_psi(ARM, "quadratic", np.zeros(9), 0.8, desc)

    def fail(*_):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        pf.save_policy(path, other)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.json"]  # no temporary left
