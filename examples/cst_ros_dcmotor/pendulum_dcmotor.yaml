# An experiment on a task no one in cst_ros wrote: the project's inverted pendulum (torque
# in) -> this package's DC-motor-driven pendulum (voltage in, a third state: the current).
# Install the package next to cst_ros first (`pip install ./examples/cst_ros_dcmotor`), then
#   cst-ros table1 --experiment examples/cst_ros_dcmotor/pendulum_dcmotor.yaml --samples 1000
#   cst-ros launch examples/cst_ros_dcmotor/pendulum_dcmotor.yaml
# `dc_motor_pendulum` is the entry point of pyproject.toml; without the install, name the
# class itself (kind: "cst_ros_dcmotor.pendulum:DCMotorPendulum", with it on PYTHONPATH).
/**:
  ros__parameters:
    experiment: pendulum_dcmotor
    seed: 0
    samples: 1000
    gamma: 0.8
    source:
      system:
        kind: inverted_pendulum
        mass: 1.0                 # kg; m l^2 = 0.25 kg m^2, g/l = 19.6 /s^2: the motor's pendulum
        length: 0.5               # m
        damping: 0.05             # N m s
        gravity: 9.8
        reward_scale: 1.0
        actions: [-6.0, 0.0, 6.0] # N m: the motor's stall torque at 12 V (k u / R)
        dt: 0.1
        substeps: 5
        state_low: [-3.141592653589793, -6.0]
        state_high: [3.141592653589793, 6.0]
        process_noise: [0.0, 0.0]
      subspace: [theta, omega]
      features: angle
      fvi_samples: 3000
      sample_handling: replace
      stop: psi
    target:
      system:
        kind: dc_motor_pendulum
        mass: 1.0                 # kg
        length: 0.5               # m
        damping: 0.05             # N m s
        resistance: 2.0           # Ohm
        inductance: 0.05          # H; L/R = 25 ms, a quarter of a control period
        motor_constant: 1.0       # N m/A = V s/rad at the output shaft
        actions: [-12.0, 0.0, 12.0]   # V
        dt: 0.1
        substeps: 10
        state_low: [-3.141592653589793, -6.0, -6.0]   # rad, rad/s, A
        state_high: [3.141592653589793, 6.0, 6.0]
        process_noise: [0.0, 0.0, 0.0]
      subspace: [theta, omega]
      features: angle
    mapping:
      beta1: 0.9
      scale_subspace: false
      subspace: given
      use_successors: true
      n_neighbors: 16
    transfer:
      beta2: 1.5
      n_neighbors: 16
    fvi:
      max_outer: 10
      rollout_length: 10
      sample_handling: accumulate
      stop: policy
    evaluation:
      n_starts: 300
      monitor_starts: 100
      horizon: 50
