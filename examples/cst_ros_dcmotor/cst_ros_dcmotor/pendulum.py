"""A pendulum driven through a gearbox by a DC motor: voltage in, three states.

    J theta''  = k i - b theta' + m g l sin(theta)       (theta = 0 upright, J = m l^2)
    L i'       = u - R i - k theta'                       (k: torque and back-EMF constant
                                                           at the output shaft)

The controller sets the armature voltage u [V]; the torque follows the current i, which
lags the voltage by L/R and falls with speed (back-EMF).  Against the inverted pendulum
of cst_ros (torque in, two states) it has another action, another unit and a third state
variable: transfer goes through the common subspace (theta, omega).

The robot's JointState view reports theta and omega (joint ``pendulum``), not the current:
a controller derives it from omega and the voltage applied over the last step (the
effort of ``pendulum``), as the current that voltage settles to, i = (u - k omega) / R.
L/R = 25 ms is a quarter of a control period, so that is the current within a few per cent
of the voltage step; the start states (at rest, 0 V) carry that same current.
"""

import numpy as np

from cst_ros.core.systems import System


class DCMotorPendulum(System):
    """The task contract of cst_ros (docs/tasks.md), for a DC-motor-driven pendulum."""

    kind = "dc_motor_pendulum"
    state_names = ("theta", "omega", "current")
    state_units = ("rad", "rad/s", "A")
    angle_names = ("theta",)
    action_name = "voltage"
    action_unit = "V"
    joints = (("pendulum", "theta", "omega"),)
    actuated_joint = "pendulum"
    # the motor driver's current is not in the JointState view: derive_unobserved gives it
    unobserved = (("current", "derived"),)

    def __init__(
        self,
        mass: float = 1.0,
        length: float = 0.5,
        damping: float = 0.05,
        gravity: float = 9.8,
        resistance: float = 2.0,
        inductance: float = 0.05,
        motor_constant: float = 1.0,
        reward_scale: float = 1.0,
        actions: tuple = (-12.0, 0.0, 12.0),
        dt: float = 0.1,
        substeps: int = 10,
        state_low: tuple = (-np.pi, -6.0, -6.0),
        state_high: tuple = (np.pi, 6.0, 6.0),
        process_noise: tuple = (0.0, 0.0, 0.0),
    ):
        super().__init__(actions, dt, substeps, state_low, state_high, process_noise)
        for name, value in (
            ("mass", mass),
            ("length", length),
            ("gravity", gravity),
            ("resistance", resistance),
            ("inductance", inductance),
            ("motor_constant", motor_constant),
            ("reward_scale", reward_scale),
        ):
            if not value > 0:
                raise ValueError(f"{name}: expected a number > 0, got {value!r}")
        if not damping >= 0:
            raise ValueError(f"damping: expected a number >= 0, got {damping!r}")
        # every constructor argument under its own name: params() rebuilds the system
        self.mass, self.length, self.damping, self.gravity = mass, length, damping, gravity
        self.resistance, self.inductance = resistance, inductance
        self.motor_constant, self.reward_scale = motor_constant, reward_scale
        self.reward_text = f"{reward_scale:g} cos(theta)"

    def derivatives(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        # x is (3, n): one row per state variable; u is (n,) volts
        theta, omega, current = x
        inertia = self.mass * self.length**2
        out = np.empty_like(x)
        out[0] = omega
        out[1] = (
            self.motor_constant * current
            - self.damping * omega
            + self.mass * self.gravity * self.length * np.sin(theta)
        ) / inertia
        out[2] = (u - self.resistance * current - self.motor_constant * omega) / self.inductance
        return out

    def reward(self, states: np.ndarray) -> np.ndarray:
        return self.reward_scale * np.cos(np.asarray(states)[:, 0])

    def settled_current(self, omega: np.ndarray, voltage: np.ndarray) -> np.ndarray:
        """The current [A] that ``voltage`` [V] settles to at speed ``omega`` [rad/s]."""
        return (voltage - self.motor_constant * omega) / self.resistance

    def derive_unobserved(self, states: np.ndarray, applied: np.ndarray) -> np.ndarray:
        # states (n, 3) with the current NaN; applied (n,): the voltage of the last step
        states = np.array(states, dtype=float)
        states[:, 2] = self.settled_current(states[:, 1], np.asarray(applied, dtype=float))
        return states

    def sample_start_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        # theta and omega uniform in the box, the motor at 0 V: a start the view can see
        states = self.sample_states(rng, n)
        states[:, 2] = self.settled_current(states[:, 1], np.zeros(states.shape[0]))
        return states
