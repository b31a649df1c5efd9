# Pair (b) of docs/tasks.md: gymnasium Pendulum-v1 (swing-up, torque grid, dt 0.05 s, the
# env's reward) -> the project's cart-pole swing-up (Experiment 2's target, unchanged).
# Common subspace: the env's (theta, theta_dot) <-> the pole's (theta, omega); both angles
# are 0 upright.  Settings chosen on seeds 100-109; results on seeds 0-9 in docs/tasks.md.
/**:
  ros__parameters:
    experiment: gym_pendulum_cartpole
    seed: 0                       # node graph: seed of every random stream of the run
    samples: 1000                 # node graph: n target samples (cst-ros table1 sets its own)
    gamma: 0.8
    source:
      system:
        kind: "gymnasium:Pendulum-v1"
        actions: [-2.0, 0.0, 2.0]   # N m, a grid of the env's Box(-2, 2); theta'' = 15 sin(theta) + 3 u
        state_low: [-3.141592653589793, -8.0]   # rad, rad/s (the env clips |theta_dot| at 8)
        state_high: [3.141592653589793, 8.0]
        process_noise: [0.0, 0.0]
        env_kwargs:
          g: 10.0                 # m/s^2; 3 g / (2 l) = 15 /s^2 (the cart-pole's pole: 14.7)
      subspace: [theta, theta_dot]
      features: angle4            # degree 4 in (cos theta, sin theta, theta_dot); 'angle' and
                                  # gamma <= 0.95 leave the env's pendulum hanging (seeds 100-102)
      fvi_samples: 5000
      sample_handling: replace
      stop: psi
      gamma: 0.98                 # per 0.05 s: the env's pendulum needs ~3 s of pumping (|u| <= 2)
    target:
      system:
        kind: cartpole
        cart_mass: 1.0            # kg
        pole_mass: 0.1            # kg
        pole_half_length: 0.5     # m
        gravity: 9.8              # m/s^2
        x_limit: 2.5              # m, the track ends (paper: -2.5 <= x <= 2.5)
        reward_scale: 10.0        # R = 10 cos(theta)
        actions: [-10.0, 10.0]    # N
        dt: 0.05                  # s, the env's: with 0.1 s pi_tr matches the wrong successors
        substeps: 3
        state_low: [-3.141592653589793, -6.0, -2.4, -3.0]   # rad, rad/s, m, m/s: start box of
        state_high: [3.141592653589793, 6.0, 2.4, 3.0]      # sampling and evaluation; also tanh scales
        process_noise: [0.0, 0.0, 0.0, 0.0]  # rad, rad/s, m, m/s per step: Gaussian std (0: deterministic, the paper)
      subspace: [theta, omega]
      features: squashed4         # degree-4 monomials of (cos th, sin th, tanh(v/scale)); bounded,
                                  # holds (E - E_top)^2; polynomial sets make FVI spin the pole
    mapping:
      beta1: 0.9                  # rad, rad/s
      scale_subspace: false
      subspace: given             # given: the tasks' lists above; auto: found from the transitions
      use_successors: true
      n_neighbors: 16
    transfer:
      beta2: 1.5
      n_neighbors: 16
    guard:                        # negative-transfer guard (core/transfer_guard.py)
      enabled: false              # node graph: fvi_transfer falls back to random if refused
      n_starts: 200               # random target start states of the paired roll-outs
      horizon: 50                 # control steps per roll-out
      threshold: 0.0              # unit-free score (reward gain lower bound / reward span)
      confidence: 0.95            # one-sided lower bound of the per-step reward gain
    fvi:
      tol: 1.0e-3                 # relative change of Psi that ends a fit (inner loop)
      max_iter: 200                # backups per fit (inner loop)
      outer_tol: 2.0e-2           # Algorithm 4: re-sampling stops when Psi moves less
      max_outer: 15               # Algorithm 4: cap on re-sampling rounds (at 1000 samples it cycles)
      rollout_length: 10          # states per roll-out (1 s); with 20 Algorithm 4 did not settle in 30 rounds
      sample_handling: accumulate # Algorithm 4 fits the union of every round's samples (replace:
                                  # only the newest); chosen on seeds 100-109, docs/protocol.md
      stop: policy                # Algorithm 4 also stops by the policy test (psi: Psi test only)
      policy_tol: 0.02            # a round is settled if <= 2 % of the monitor's greedy actions changed
      reward_tol: 0.1             # only for stop: policy_or_reward (monitor reward moved <= 0.1); unused
      patience: 2                 # settled rounds in a row that stop Algorithm 4
    evaluation:
      n_starts: 1000
      monitor_starts: 200         # fixed states watched after every round of Algorithm 4
      horizon: 100                # 5 s
