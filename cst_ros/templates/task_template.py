"""A task of your own for cst_ros, written by `cst-ros task new` (edit it: it is yours).

As written it is a rod pendulum swung up by a torque at its pivot, theta = 0 upright:

    (m l^2 / 3) theta'' = u - b theta' + m g (l / 2) sin(theta)

Change it into your task (the state variables, the constructor's parameters, the box, the
action set, the dynamics and the reward), keeping to the contract of
``cst_ros.core.systems.System`` (docs/tasks.md, "The contract"). The experiment file next to
this one names the class as ``<module>:<Class>``; cst-ros imports it from this folder. Then:

    cst-ros task check <folder>/<module>.yaml      # both tasks of the experiment file
    cst-ros table1 --experiment <folder>/<module>.yaml --seeds 2
"""

import numpy as np

from cst_ros.core.systems import System


class TemplateTask(System):
    """A rod pendulum driven by a torque at its pivot (the template of `cst-ros task new`)."""

    # What task descriptions, bags and logs show (the experiment file names the class).
    kind = "template_task"
    # The state vector, in order, and one unit per variable: chi's subspace search
    # compares units, the task description shows them.
    state_names = ("theta", "omega")
    state_units = ("rad", "rad/s")
    # Angles are wrapped to [-pi, pi) after every step; chi and the features see them as
    # (cos, sin). Leave it empty for a task without angles.
    angle_names = ("theta",)
    action_name = "torque"
    action_unit = "N m"
    # The sensor_msgs/JointState view a robot (or the simulator node) publishes: (joint,
    # position variable, velocity variable). It must cover every state variable, or the
    # task must say which ones the robot does not report (docs/tasks.md); `commands` drive
    # the actuated joint.
    joints = (("rod", "theta", "omega"),)
    actuated_joint = "rod"

    # Every constructor parameter needs a default of a ROS parameter type (bool, int,
    # float, str or a non-empty list of one): they become the `<role>.system.*` parameters
    # of the experiment file, `--set` and the nodes.
    def __init__(
        self,
        mass: float = 1.0,  # kg
        length: float = 1.0,  # m
        damping: float = 0.1,  # N m s
        gravity: float = 9.8,  # m/s^2
        reward_scale: float = 1.0,
        actions: tuple = (-8.0, 0.0, 8.0),  # N m: the action set (a finite list)
        dt: float = 0.1,  # s per control step
        substeps: int = 5,  # RK4 sub-steps per control step
        state_low: tuple = (-np.pi, -8.0),  # the box states are sampled in (rad, rad/s)
        state_high: tuple = (np.pi, 8.0),
        process_noise: tuple = (0.0, 0.0),  # std. dev. per state variable, its unit
    ):
        super().__init__(actions, dt, substeps, state_low, state_high, process_noise)
        for name, value in (
            ("mass", mass),
            ("length", length),
            ("gravity", gravity),
            ("reward_scale", reward_scale),
        ):
            if not value > 0:
                raise ValueError(f"{name}: expected a number > 0, got {value!r}")
        if not damping >= 0:
            raise ValueError(f"damping: expected a number >= 0, got {damping!r}")
        # Every other argument under its own name: params() rebuilds the system from them.
        self.mass, self.length, self.damping = float(mass), float(length), float(damping)
        self.gravity, self.reward_scale = float(gravity), float(reward_scale)
        self.reward_text = f"{self.reward_scale:g} cos(theta)"

    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """dx/dt of transposed states x (d, n), one row per variable, and actions u (n,).

        Vectorised over the batch: numpy on whole rows, no Python loop over states. (A
        task stepped in discrete time implements ``dynamics(states, actions)`` instead.)"""
        theta, omega = x
        inertia = self.mass * self.length**2 / 3.0
        gravity_torque = self.mass * self.gravity * (self.length / 2.0) * np.sin(theta)
        out = np.empty_like(x)
        out[0] = omega
        out[1] = (u - self.damping * omega + gravity_torque) / inertia
        return out

    def reward(self, states: np.ndarray) -> np.ndarray:
        """R(s) of states (n, d): (n,), highest upright. (A reward of the transition
        r(s, a, s') is ``transition_reward(states, actions, next_states)`` instead.)"""
        return self.reward_scale * np.cos(np.asarray(states)[:, 0])
