"""core/closed_loop.py: the controller's policy switch, deadlines, state view and summary."""

import math

import numpy as np
import pytest

from cst_ros.core.closed_loop import (
    Candidate,
    Deadlines,
    PolicySwitch,
    act,
    check_box,
    closed_loop_summary,
    state_from_joints,
)
from cst_ros.core.config import ExperimentConfig, config_path
from cst_ros.core.tasks import make_system


def target_system():
    return make_system(**ExperimentConfig.from_yaml(config_path("mass_spring")).target.system)


# -- the core, in-process ---------------------------------------------------------------
class Const:
    def __init__(self, a):
        self.a = a

    def predict(self, s):
        return np.full(len(s), self.a)


def test_best_takes_pi_tr_then_only_better_fvi_policies():
    sw = PolicySwitch("best")
    assert sw.offer(Candidate("pi_tr", Const(0.0)))
    assert sw.offer(Candidate("fvi:/a", Const(1.0), 5.0))  # any scored FVI beats pi_tr
    assert not sw.offer(Candidate("fvi:/b", Const(1.0), 4.0))
    assert not sw.offer(Candidate("pi_tr", Const(0.0)))  # a rebuilt pi_tr: no score
    assert sw.offer(Candidate("fvi:/c", Const(1.0), 6.0))
    assert sw.current.name == "fvi:/c" and sw.swaps == 2
    assert set(sw.seen) == {"pi_tr", "fvi:/a", "fvi:/b", "fvi:/c"}


def test_a_fixed_mode_takes_only_its_policy():
    sw = PolicySwitch("fvi:/a")
    assert not sw.offer(Candidate("pi_tr", Const(0.0)))
    assert not sw.offer(Candidate("fvi:/b", Const(0.0), 9.0))
    assert sw.offer(Candidate("fvi:/a", Const(0.0), 1.0))
    with pytest.raises(ValueError, match="expected 'best', 'pi_tr', 'fvi:<FVI node"):
        PolicySwitch("fvi:")


def test_deadlines_count_late_commands_and_give_percentiles():
    d = Deadlines(period=0.1)
    assert math.isnan(d.summary()["latency_p99_ms"])
    for x in [0.001] * 98 + [0.05, 0.2]:
        d.add(x)
    s = d.summary()
    assert s["commands"] == 100 and s["misses"] == 1
    assert s["latency_p50_ms"] == pytest.approx(1.0) and s["latency_max_ms"] == pytest.approx(200)


def test_the_state_view_is_read_by_joint_name_and_checked():
    sys_ = target_system()  # joints mass1 (x1, v1), mass2 (x2, v2)
    s = state_from_joints(sys_, ["mass2", "mass1"], [0.3, 0.1], [0.4, 0.2])
    assert s.tolist() == [0.1, 0.2, 0.3, 0.4]
    with pytest.raises(ValueError, match=r"joint\(s\) \['mass2'\] missing"):
        state_from_joints(sys_, ["mass1"], [0.0], [0.0])
    with pytest.raises(ValueError, match=r"not finite: x1 = nan"):
        state_from_joints(sys_, ["mass1", "mass2"], [np.nan, 0.0], [0.0, 0.0])
    check_box(sys_, np.array([3.0 + 3 * 4.0, 0.0, 0.0, 0.0]))  # exactly at the margin
    with pytest.raises(ValueError, match="x1 = .* beyond the task's box by more than 3 box"):
        check_box(sys_, np.array([3.0 + 3 * 4.0 + 1e-9, 0.0, 0.0, 0.0]))


def test_an_action_outside_the_action_set_is_never_returned():
    sys_ = target_system()
    assert act(Const(10.0), sys_, np.zeros(4)) == 10.0
    with pytest.raises(ValueError, match="not in the action set"):
        act(Const(3.0), sys_, np.zeros(4))


def test_the_summary_scores_a_trajectory_as_evaluation_does():
    from cst_ros.core.evaluation import evaluate_policy

    sys_ = target_system()
    from cst_ros.core.policies import rollout

    start = np.array([[1.0, 0.0, 2.0, 0.0]])
    S, A = rollout(sys_, Const(10.0), start, 50)
    got = closed_loop_summary(sys_, S[:, 0], A[:, 0])
    ev = evaluate_policy(sys_, Const(10.0), start, 50)
    assert got["steps"] == 50
    assert got["return"] == pytest.approx(ev["return"], abs=1e-12)
    assert got["final_reward"] == pytest.approx(ev["final_reward"], abs=1e-12)
