# Experiment 1 of the paper (Section 6.1): single -> double mass-spring-damper.
# ROS 2 parameter file: every cst_ros node reads the parameters it needs from here
# (nested keys become dotted parameter names, e.g. target.system.mass1), and
# `cst-ros table1` reads the same file.  Units are given next to each value.
# The file only overrides: every parameter's default, unit, range and description live in
# cst_ros/core/config.py (ExperimentConfig; `ros2 param describe` shows them); a key left
# out keeps its default, an unknown key is an error.  Values equal to the defaults are kept
# here for the reader.
/**:
  ros__parameters:
    experiment: mass_spring
    seed: 0                       # node graph: seed of every random stream of the run
    samples: 1000                 # node graph: n target samples (cst-ros table1 sets its own)
    gamma: 0.8                    # discount of Algorithms 1 and 4 (paper: 0.8)
    source:
      system:
        kind: single_mass
        mass: 1.0                 # kg
        stiffness: 15.0           # N/m  (15 N holds the mass at x = 1 m)
        damping: 1.0              # N s/m (damping ratio 0.13: it rings unless braked)
        goal_position: 1.0        # m
        position_tolerance: 0.1   # m, |x1 - 1| <= this earns the goal reward
        velocity_tolerance: 0.2   # m/s (not used by the single mass's reward)
        goal_reward: 1.0          # +1 at the goal, -1 elsewhere
        actions: [-15.0, 0.0, 15.0]            # N
        dt: 0.2                   # s, control step (gamma^5 = 0.33 after 1 s)
        substeps: 4               # RK4 sub-steps per control step
        state_low: [-1.0, -3.0]   # m, m/s: box for random states
        state_high: [3.0, 3.0]
        process_noise: [0.0, 0.0] # m, m/s per step: Gaussian std (0: deterministic, the paper)
      subspace: [x1, v1]          # common subspace S_c: mass 1 position and velocity
      features: quadratic         # paper: (x^2, x, v^2, v, 1)
      fvi_samples: 5000           # f of the source FVI (paper: 5000)
      sample_handling: replace    # pi1*'s Algorithm 4: the newest samples only, Psi test
      stop: psi                   # (accumulate leaves the pendulum down: docs/protocol.md)
    target:
      system:
        kind: double_mass
        mass1: 1.0                # kg
        mass2: 1.0                # kg
        stiffness1: 15.0          # N/m, wall - mass 1
        stiffness2: 15.0          # N/m, mass 1 - mass 2
        damping1: 1.0             # N s/m
        damping2: 1.0             # N s/m
        goal_position: 1.0        # m
        position_tolerance: 0.1   # m
        velocity_tolerance: 0.2   # m/s, |v1| <= this is "velocity 0"
        goal_reward: 10.0         # +10 at the goal, -10 elsewhere
        actions: [-15.0, -10.0, 0.0, 10.0, 15.0]  # N (the paper's second -15 is +15)
        dt: 0.2
        substeps: 4
        state_low: [-1.0, -3.0, -1.0, -3.0]
        state_high: [3.0, 3.0, 3.0, 3.0]
        process_noise: [0.0, 0.0, 0.0, 0.0]  # m, m/s, m, m/s per step: Gaussian std (0: deterministic, the paper)
      subspace: [x1, v1]
      features: quadratic         # (x1^2, x1, v1^2, v1, x2^2, x2, v2^2, v2, 1)
    mapping:                      # Algorithm 2
      beta1: 0.9                  # pattern distance, units of S_c (m, m/s)
      scale_subspace: false
      subspace: given             # given: the tasks' lists above; auto: found from the transitions
      use_successors: true
      n_neighbors: 16
    transfer:                     # Algorithm 3
      beta2: 1.5                  # successor distance, source-state units
      n_neighbors: 16
    guard:                        # negative-transfer guard (core/transfer_guard.py)
      enabled: false              # node graph: fvi_transfer falls back to random if refused
      n_starts: 200               # random target start states of the paired roll-outs
      horizon: 50                 # control steps per roll-out
      threshold: 0.0              # unit-free score (reward gain lower bound / reward span)
      confidence: 0.95            # one-sided lower bound of the per-step reward gain
    fvi:                          # Algorithms 1 and 4
      tol: 1.0e-4                 # max|dPsi| <= tol * max(1, max|Psi|)
      max_iter: 200                # backups per fit (inner loop)
      outer_tol: 2.0e-2           # Algorithm 4: re-sampling stops when Psi moves less
      max_outer: 30               # Algorithm 4: cap on re-sampling rounds
      rollout_length: 20          # states per roll-out when sampling by a policy
      sample_handling: accumulate # Algorithm 4 fits the union of every round's samples (replace:
                                  # only the newest); chosen on seeds 100-109, docs/protocol.md
      stop: policy                # Algorithm 4 also stops by the policy test (psi: Psi test only)
      policy_tol: 0.02            # a round is settled if <= 2 % of the monitor's greedy actions changed
      reward_tol: 0.1             # only for stop: policy_or_reward (monitor reward moved <= 0.1); unused
      patience: 2                 # settled rounds in a row that stop Algorithm 4
    evaluation:
      n_starts: 1000              # random start states (paper: 1000)
      monitor_starts: 200         # fixed states watched after every round of Algorithm 4
      horizon: 50                 # control steps (10 s)
