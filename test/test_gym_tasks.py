"""gymnasium environments as tasks (``gymnasium:<env id>``): equal to gymnasium itself.

For each of the five classic-control envs, 200 random states of the task's box under
every action: the successor state, the reward and the termination are gymnasium's own
``env.step`` results exactly, and the evaluation start states are its seeded ``reset()``.
"""

import gymnasium as gym  # the test extra pulls it in: a missing gymnasium is a failure
import numpy as np
import pytest

from cst_ros.core.config import ExperimentConfig
from cst_ros.core.gym_tasks import ENVS
from cst_ros.core.tasks import make_system, system_defaults

KINDS = [f"gymnasium:{env_id}" for env_id in ENVS]


@pytest.mark.parametrize("kind", KINDS)
def test_step_reward_and_termination_equal_gymnasium_exactly(kind):
    system = make_system(kind)
    env_id = kind.split(":", 1)[1]
    env = gym.make(env_id)  # with gymnasium's own wrappers (checker, order, time limit)
    states = system.sample_states(np.random.default_rng(7), 200)
    n = states.shape[0]
    ends = 0
    for a in system.actions:
        nxt = system.step(states, np.full(n, a))
        reward = system.transition_reward(states, np.full(n, a), nxt)
        done = system.terminal(nxt) if system.episodic else np.zeros(n, dtype=bool)
        for i in range(n):
            env.reset(seed=i)
            env.unwrapped.state = states[i].copy()
            space = env.action_space
            action = int(a) if hasattr(space, "n") else np.array([a], dtype=space.dtype)
            _, r, terminated, _, _ = env.step(action)
            want = np.asarray(env.unwrapped.state, dtype=np.float64)
            assert np.array_equal(nxt[i], want), (kind, a, states[i], nxt[i], want)
            assert reward[i] == r, (kind, a, states[i], reward[i], r)
            assert bool(done[i]) == bool(terminated), (kind, a, states[i])
            ends += bool(terminated)
    if system.episodic:
        assert ends > 0, f"{kind}: no state of the test ended an episode: the test saw nothing"


@pytest.mark.parametrize("kind", KINDS)
def test_the_state_is_the_envs_own_and_starts_are_its_reset(kind):
    system = make_system(kind)
    env = gym.make(kind.split(":", 1)[1])
    assert system.max_episode_steps == env.spec.max_episode_steps
    assert system.state_dim == len(np.asarray(env.reset(seed=0)[1] or env.unwrapped.state))
    seeds = np.random.default_rng(3).integers(2**31, size=5).tolist()
    starts = system.sample_start_states(np.random.default_rng(3), 5)
    for seed, start in zip(seeds, starts):
        env.reset(seed=seed)
        assert np.array_equal(start, np.asarray(env.unwrapped.state, dtype=np.float64))
    assert system.score_metric == "return" and system.describe()["start_states"] == "own"


def test_env_kwargs_are_system_parameters_checked_by_the_env_table():
    assert system_defaults("gymnasium:Pendulum-v1")["env_kwargs"] == {"g": 10.0}
    config = ExperimentConfig.from_dict(
        {
            "source": {
                "system": {"kind": "gymnasium:Pendulum-v1", "env_kwargs": {"g": 9.81}},
                "subspace": ["theta", "theta_dot"],
            },
            # an angle pairs with an angle (Algorithm 2)
            "target": {"system": {"kind": "cartpole"}, "subspace": ["theta", "omega"]},
        }
    )
    assert config.source.system["env_kwargs"] == {"g": 9.81}
    system = make_system(**config.source.system)
    assert system.env.g == 9.81 and make_system(**{"kind": system.kind, **system.params()})
    for bad, reason in (
        ({"gee": 9.81}, r"no parameter\(s\) \['gee'\]"),
        ({"g": 10}, "expected float, got 10"),
        (9.81, "expected a mapping"),
    ):
        with pytest.raises(ValueError, match=reason):
            ExperimentConfig.from_dict(
                {"source": {"system": {"kind": "gymnasium:Pendulum-v1", "env_kwargs": bad}}}
            )


def test_only_the_envs_of_the_table_can_be_named():
    for kind, reason in (
        ("gymnasium:LunarLander-v3", "has no table entry"),
        ("gymnasium:os:system", "has no table entry"),
    ):
        with pytest.raises(ValueError, match=reason):
            make_system(kind)


def test_actions_are_the_envs_indices_or_a_grid_in_its_unit():
    with pytest.raises(ValueError, match="discrete actions 0..1"):
        make_system("gymnasium:CartPole-v1", actions=[0.0, 2.0])
    grid = make_system("gymnasium:Pendulum-v1", actions=[-2.0, -1.0, 0.0, 1.0, 2.0])
    assert grid.actions.tolist() == [-2.0, -1.0, 0.0, 1.0, 2.0]
    with pytest.raises(ValueError, match="takes the indices"):
        make_system("gymnasium:Acrobot-v1").step(np.zeros((1, 4)), [0.5])
