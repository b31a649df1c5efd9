"""Each encode/decode pair of the wire protocol (cst_ros/ros/messages.py) in-process: the
decoder returns what the encoder was given, the byte layout is the documented one, and a
decoder refuses a broken message with a reason that names the field."""

import json

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from std_msgs.msg import Float64MultiArray, String  # noqa: E402

from cst_ros.core.experiment import Setup, learn_chi  # noqa: E402
from cst_ros.ros import messages as wire  # noqa: E402
from cst_ros.ros.arrays import msg_tags  # noqa: E402

SETUP = Setup.load("mass_spring")


def description(role):
    system = SETUP.source if role == "source" else SETUP.target
    space = SETUP.source_space if role == "source" else SETUP.target_space
    return dict(system.describe(), role=role, subspace=list(space.subspace), features="quadratic")


def wire_copy(msg):
    """The message as a subscriber gets it: serialized and deserialized."""
    return deserialize_message(serialize_message(msg), type(msg))


def test_transitions_round_trip_and_layout():
    desc = description("target")
    d = len(desc["state_names"])
    rows = np.zeros((3, 2 * d + 1))
    rows[:, d] = desc["actions"][0]
    msg = wire.encode_transitions(rows, 500, 1000)
    assert [x.label for x in msg.layout.dim] == ["batch", "dim", "first_row:500", "total:1000"]
    got, first = wire.decode_transitions(wire_copy(msg), desc)
    np.testing.assert_array_equal(got, rows)
    assert first == 500
    rows[0, d] = 1e-3  # not an action
    with pytest.raises(ValueError, match="column a: 1 action"):
        wire.decode_transitions(wire.encode_transitions(rows, 0, 3), desc)
    with pytest.raises(ValueError, match="expected shape"):
        wire.decode_transitions(wire.encode_transitions(rows[:, :-1], 0, 3), desc)


def test_task_description_round_trip():
    desc = description("source")
    msg = wire.encode_task_description(desc)
    assert isinstance(msg, String) and json.loads(msg.data) == desc
    assert wire.same_task(wire.parse_description(wire_copy(msg), "source"), desc)
    with pytest.raises(ValueError, match="'role' is 'source' on the target topic"):
        wire.parse_description(msg, "target")


def test_chi_round_trip():
    chi = learn_chi(SETUP, 200, 0)
    msg = wire_copy(wire.encode_chi(chi, description("source"), description("target")))
    tags = msg_tags(msg)
    assert [t.split(":", 1)[0] for t in tags] == [
        "x_dim",
        "y_dim",
        "lwr",
        "source_space",
        "target_space",
    ]
    back = wire.decode_chi(msg, chi.beta1)
    for a, b in zip(back.training_set(), chi.training_set()):
        np.testing.assert_array_equal(a, b)
    states = SETUP.target.sample_states(np.random.default_rng(1), 5)
    np.testing.assert_array_equal(back.predict(states), chi.predict(states))
    np.testing.assert_array_equal(wire.chi_rows(msg), np.concatenate(chi.training_set(), axis=1))
    msg.layout.dim[-1].label = "target_space:[1]"
    with pytest.raises(ValueError, match="tag target_space: expected an object"):
        wire.decode_chi(msg, chi.beta1)


def test_psi_round_trip():
    psi = np.arange(6.0)
    msg = wire_copy(wire.encode_psi(psi, "quadratic", "source"))
    assert msg_tags(msg) == ["features:quadratic", "mode:source"]
    features, back = wire.decode_psi(msg)
    assert features == "quadratic"
    np.testing.assert_array_equal(back, psi)
    with pytest.raises(ValueError, match="features:<kind>"):
        wire.decode_psi(wire.encode_psi(psi, "nonsense", "source"))
    assert wire.decode_psi(wire.encode_psi(psi, "nonsense", "x"), validate=False)[0] == "nonsense"


def test_pi_tr_checks_columns_and_actions():
    desc = description("target")
    d = len(desc["state_names"])

    class Fake:  # what encode_pi_tr reads of a TransferredPolicy
        states_ = np.zeros((4, d))
        actions_ = np.full(4, desc["actions"][0])
        action_set_ = np.asarray(desc["actions"])
        accepted_fraction_ = 0.5

    msg = wire_copy(wire.encode_pi_tr(Fake()))
    assert msg_tags(msg)[1] == "accepted_fraction:0.500000"
    assert wire.decode_pi_tr(msg, desc).shape == (4, d + 1)
    Fake.actions_ = np.full(4, 0.123)
    with pytest.raises(ValueError, match="column a2"):
        wire.decode_pi_tr(wire.encode_pi_tr(Fake()), desc)


def test_model_query_rows():
    desc = description("source")
    s = np.zeros((2, len(desc["state_names"])))
    a = np.array(desc["actions"][:1] * 2, dtype=float)
    s2, a2 = wire.decode_model_request(wire.encode_model_request(s, a), desc)
    np.testing.assert_array_equal(s2, s)
    np.testing.assert_array_equal(a2, a)
    succ, rew = wire.decode_model_reply(wire.encode_model_reply(s + 1, np.array([1.0, 2.0])))
    np.testing.assert_array_equal(succ, s + 1)
    np.testing.assert_array_equal(rew, [1.0, 2.0])
    with pytest.raises(ValueError, match="model query: expected rows"):
        wire.decode_model_request(s, desc)


def test_commands_diagnostics_experiment_json():
    actions = description("source")["actions"]
    assert wire.decode_command(Float64MultiArray(data=[float(actions[0])]), actions) == actions[0]
    with pytest.raises(ValueError, match="expected data = \\[force\\]"):
        wire.decode_command(Float64MultiArray(data=[1.0, 2.0]), actions)
    diag = wire_copy(wire.encode_diagnostics("cst_ros/mapper/chi", "ok", {"a": 1, "run_id": "r"}))
    assert wire.decode_diagnostics(diag) == {"a": "1", "run_id": "r"}
    assert diag.status[0].hardware_id == "cst_ros"
    exp = wire.encode_experiment("/x.yaml", {"seed": 3}, "run-1", ["/mapper"])
    assert wire.decode_experiment(exp) == {
        "params_file": "/x.yaml",
        "run_id": "run-1",
        "reporters": ["/mapper"],
        "parameters": {"seed": 3},
    }
    with pytest.raises(ValueError, match="'parameters' must be a JSON object"):
        wire.decode_experiment(json.dumps({"parameters": []}))
    assert wire.decode_json_object(wire.encode_json({"x": 1}), "result") == {"x": 1}
    with pytest.raises(ValueError, match="result: expected a JSON object"):
        wire.decode_json_object(String(data="[1]"), "result")


def test_services_name_their_topic_pairs():
    assert wire.MODEL.topics() == ("model/request", "model/reply")
    assert wire.PI_TR_RPC.topics("/pi_tr") == ("/pi_tr/request", "/pi_tr/reply")
    req, rep = wire.CHI_RPC.as_topics()
    assert (req.name, rep.name, req.qos, rep.qos) == ("chi/request", "chi/reply", "rpc", "rpc")


def test_launch_status_round_trip_and_refusals():
    msg = wire.encode_launch_status("run-1", "/_j", "join", "failed", "mapper died", ["mapper"])
    assert wire.decode_launch_status(msg) == {
        "run_id": "run-1",
        "launch": "/_j",
        "role": "join",
        "state": "failed",
        "reason": "mapper died",
        "nodes": ["mapper"],
    }
    with pytest.raises(ValueError, match="state must be one of"):
        wire.encode_launch_status("run-1", "/_j", "join", "crashed")
    for bad in (
        {"run_id": "r", "launch": "/l", "role": "boss", "state": "done", "reason": ""},
        {"run_id": 3, "launch": "/l", "role": "lead", "state": "done", "reason": ""},
    ):
        with pytest.raises(ValueError, match="/cst_ros/launch_status"):
            wire.decode_launch_status(String(data=json.dumps(bad)))


def test_rollout_samples_round_trip_and_column_check():
    rng = np.random.default_rng(0)
    H, A, n, d = 4, 3, 5, 2
    states, successors = rng.normal(size=(H + 1, n, d)), rng.normal(size=(H + 1, A, n, d))
    actions = rng.choice([-15.0, 0.0, 15.0], size=(H, n))
    rows = wire.encode_rollout_samples(states, actions, successors)
    assert rows.shape == ((H + 1) * n, (A + 1) * d + 2)
    s, a, succ = wire.decode_rollout_samples(rows, n, H, A, d)
    assert np.array_equal(s, states) and np.array_equal(a, actions)
    assert np.array_equal(succ, successors) and succ.flags.c_contiguous
    # a reply of another task's width is refused by name, not reshaped into nonsense
    with pytest.raises(ValueError, match=r"'samples' reply has .* = 10 columns .* got 9"):
        wire.decode_rollout_samples(rows[:, :-1], n, H, A, d)
    rows_, tags = wire.encode_rollout_request(
        states[0], H, "quadratic", [1.0] * 5, None, successors=True
    )
    assert wire.decode_rollout_request(rows_, tags, d)[-1] == "samples"
