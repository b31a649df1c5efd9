"""The nodes' input validation in-process: whatever arrives, a ValueError with a reason or
a value the nodes can use, never another exception (which would reach the executor)."""

import json

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
pytest.importorskip("hypothesis", reason="hypothesis is not installed")

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

from cst_ros.core._validation import MAX_ABS  # noqa: E402
from cst_ros.core.experiment import Setup  # noqa: E402
from cst_ros.core.features import Features  # noqa: E402
from cst_ros.core.state_space import StateSpace  # noqa: E402
from cst_ros.nodes.common import RemoteSystem  # noqa: E402
from cst_ros.ros.arrays import batch_to_msg, msg_to_batch  # noqa: E402
from cst_ros.ros.messages import check_actions, decode_chi, parse_description, space_from_json  # noqa: E402
from cst_ros.ros.messages import encode_chi as chi_msg  # noqa: E402
from cst_ros.ros.throttle import ThrottledLog  # noqa: E402

FAST = settings(max_examples=300, derandomize=True, deadline=None, database=None)
SETUP = Setup.load("pendulum_cartpole")


def description(system, role, subspace, features):
    d = system.describe()
    d.update(role=role, subspace=subspace, features=features, seed=0, samples=10, transitions=10)
    return d


GOOD = description(SETUP.target, "target", ["theta", "omega"], "squashed4")
json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False)
    | st.text(max_size=8),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4)
    ),
    max_leaves=10,
)


def test_the_real_descriptions_pass():
    for system, role in ((SETUP.source, "source"), (SETUP.target, "target")):
        d = description(system, role, ["theta", "omega"], "angle")
        assert parse_description(json.dumps(d), role)["kind"] == system.kind


@pytest.mark.parametrize(
    "key, value, reason",
    [
        ("state_names", 5, "'state_names' must be a list of strings"),
        ("state_names", ["theta", "theta", "x", "xdot"], "duplicate"),
        ("angle_names", ["phi"], "'angle_names' must be distinct names of state_names"),
        ("subspace", [], "'subspace' must not be empty"),
        ("actions", [1e7], "magnitude bound"),
        ("actions", [1.0, 1.0], "distinct"),
        ("actions", [True], "finite numbers"),
        ("dt", -0.1, "'dt' must be a number"),
        ("dt", "0.1", "'dt' must be a number"),
        ("state_low", [0.0, 0.0, 0.0], "has 3 entries, expected 4"),
        ("state_high", [-9.0, -9.0, -9.0, -9.0], "must exceed"),
        ("features", "cubic", "'features' must be one of"),
        ("features", "rbf1", "'features' must be one of"),
        ("kind", ["cartpole"], "'kind' must be a string"),
        ("kind", "triple_mass", "unknown system kind 'triple_mass'"),
        ("kind", "os:system", "names a module to import"),
        ("kind", "gymnasium:Foo-v0", "has no table entry"),
        ("terminal", "yes", "'terminal' must be true or false"),
        ("transition_reward", 1, "'transition_reward' must be true or false"),
        ("score_metric", "best", "'score_metric' must be one of"),
        ("max_episode_steps", 0, "'max_episode_steps' must be an integer"),
        ("start_states", "sky", "'start_states' must be 'box' or 'own'"),
        ("role", "source", "'role' is 'source' on the target topic"),
        ("substeps", 2.5, "'substeps' must be an integer"),
        ("params", 1, "'params' must be a JSON object"),
        ("params", {"process_noise": [0.1]}, "'params' do not build a cartpole"),
    ],
)
def test_each_field_is_checked(key, value, reason):
    with pytest.raises(ValueError, match=reason):
        parse_description(json.dumps(dict(GOOD, **{key: value})), "target")


@pytest.mark.parametrize("text", ["[" * 100_000, '{"dt": NaN}', "", "5", "null"])
def test_not_an_object_is_a_value_error(text):
    with pytest.raises(ValueError, match="task description"):
        parse_description(text)


@FAST
@given(key=st.sampled_from(sorted(GOOD)), value=json_values)
def test_any_field_value_gives_a_usable_description_or_a_value_error(key, value):
    text = json.dumps(dict(GOOD, **{key: value}))
    try:
        d = parse_description(text, "target")
    except ValueError:
        return
    # what the nodes then build from it must work
    system = RemoteSystem(d, client=None)
    StateSpace(d["state_names"], d["angle_names"], d["subspace"])
    Features.for_system(d["features"], system)
    check_actions(np.array(d["actions"]), system.actions, "actions")


@FAST
@given(value=json_values)
def test_space_tags_parse_or_raise_value_error(value):
    try:
        space = space_from_json(json.dumps(value), "tag")
    except ValueError:
        return
    assert isinstance(space, StateSpace)


def _real_chi():
    from cst_ros.core.experiment import learn_chi

    setup = Setup.load("mass_spring")
    chi = learn_chi(setup, n=100, seed=0)
    src = description(setup.source, "source", ["x1", "v1"], "quadratic")
    tgt = description(setup.target, "target", ["x1", "v1"], "quadratic")
    return chi_msg(chi, src, tgt)


CHI = _real_chi()
BETA1 = 0.9  # mapping.beta1


def test_the_real_chi_message_round_trips():
    chi = decode_chi(CHI, BETA1)
    assert chi.predict(np.zeros((1, 4))).shape == (1, 2)


@FAST
@given(
    index=st.integers(0, 20),
    label=st.one_of(
        st.text(max_size=30),
        json_values.map(lambda v: "lwr:" + json.dumps(v)),
        json_values.map(lambda v: "source_space:" + json.dumps(v)),
        st.sampled_from(["x_dim:4", "x_dim:-1", "x_dim:abc", "y_dim:3", "target_space:[]"]),
    ),
)
def test_a_chi_message_with_any_tag_replaced_is_rebuilt_or_refused(index, label):
    import copy

    msg = copy.deepcopy(CHI)
    dims = list(msg.layout.dim)
    i = 2 + index % (len(dims) - 2)
    dims[i] = MultiArrayDimension(label=label, size=1, stride=1)
    msg.layout.dim = dims
    try:
        chi = decode_chi(msg, BETA1)
    except ValueError:
        return
    assert np.isfinite(chi.predict(np.zeros((1, 4)))).all()


@FAST
@given(
    n=st.integers(0, 2**32 - 1),
    d=st.integers(0, 2**32 - 1),
    s0=st.integers(0, 2**32 - 1),
    s1=st.integers(0, 2**32 - 1),
    data=st.lists(st.floats(), max_size=20),
    offset=st.integers(0, 3),
)
def test_any_layout_unpacks_within_the_limits_or_raises_value_error(n, d, s0, s1, data, offset):
    msg = Float64MultiArray(data=data)
    msg.layout.dim = [
        MultiArrayDimension(label="batch", size=n, stride=s0),
        MultiArrayDimension(label="dim", size=d, stride=s1),
    ]
    msg.layout.data_offset = offset
    try:
        x = msg_to_batch(msg, max_abs=MAX_ABS)
    except ValueError:
        return
    assert x.shape[0] >= 1 and np.isfinite(x).all() and (np.abs(x) <= MAX_ABS).all()


def test_magnitude_bound_names_the_rows():
    msg = batch_to_msg(np.array([[0.0, 1.0], [1e308, 0.0]]))
    with pytest.raises(ValueError, match=r"1 row\(s\) exceed the magnitude bound .*row 1"):
        msg_to_batch(msg, max_abs=MAX_ABS)


def test_action_set_check():
    check_actions(np.array([15.0, -10.0]), [-15, -10, 0, 10, 15], "a")
    with pytest.raises(ValueError, match=r"1 action\(s\) not in the action set"):
        check_actions(np.array([15.0, 1e6]), [-15, -10, 0, 10, 15], "a")


class _Logger:
    def __init__(self):
        self.lines = []

    def warning(self, text):
        self.lines.append(("W", text))

    def error(self, text):
        self.lines.append(("E", text))


def test_throttled_log_keeps_one_line_per_key_and_counts_the_rest(monkeypatch):
    import cst_ros.ros.throttle as throttle

    now = [100.0]
    monkeypatch.setattr(throttle.time, "monotonic", lambda: now[0])
    log = _Logger()
    t = ThrottledLog(log, period=10.0)
    assert t.warning("a", "first") and not t.warning("a", "again") and t.error("b", "other")
    for _ in range(5):
        t.warning("a", "again")
    now[0] += 10.0
    assert t.warning("a", "later")
    assert log.lines == [
        ("W", "first"),
        ("E", "other"),
        ("W", "later [6 similar line(s) suppressed in the last 10 s]"),
    ]
