# Pair (a) of docs/tasks.md: the project's inverted pendulum -> gymnasium CartPole-v1
# (balance; the episode ends at |theta| > 12 deg or |x| > 2.4 m; two discrete actions).
# Common subspace: the pendulum's (theta, omega) <-> the pole's (theta, theta_dot).
# Settings chosen on seeds 100-109; results on seeds 0-9 in docs/tasks.md.
/**:
  ros__parameters:
    experiment: pendulum_gym_cartpole
    seed: 0
    samples: 1000
    gamma: 0.95                   # 20 steps = 0.4 s at the env's 0.02 s
    source:
      system:
        kind: inverted_pendulum
        mass: 2.25                # kg; m l^2 = 1 kg m^2, g/l = 14.7 /s^2 (the pole: ~15.8)
        length: 0.6666666666666666  # m
        damping: 0.0
        gravity: 9.8
        reward_scale: 1.0         # R = cos(theta)
        actions: [-15.0, 0.0, 15.0]   # N m; 10 N on the cart: ~14.6 rad/s^2 on the pole
        dt: 0.02                  # s, the env's tau
        substeps: 1
        state_low: [-0.5, -3.0]   # rad, rad/s: near upright, where the target lives
        state_high: [0.5, 3.0]
        process_noise: [0.0, 0.0]
      subspace: [theta, omega]
      features: angle
      fvi_samples: 3000
      sample_handling: replace
      stop: psi
    target:
      system:
        kind: "gymnasium:CartPole-v1"
        actions: [0.0, 1.0]       # push left, push right (the env's indices)
        state_low: [-2.4, -2.0, -0.2, -2.0]   # m, m/s, rad, rad/s
        state_high: [2.4, 2.0, 0.2, 2.0]
        process_noise: [0.0, 0.0, 0.0, 0.0]
        env_kwargs:
          sutton_barto_reward: false
      subspace: [theta, theta_dot]
      features: quadratic_cross   # the pole angle raw (it never wraps: |theta| > 12 deg ends);
                                  # 'angle' adds cos^2 + sin^2 = 1 to the constant (rank-deficient;
                                  # diverged in 9 of 90 runs on seeds 100-109, lower A4 in every arm)
    mapping:
      beta1: 0.2
      scale_subspace: true
      subspace: given
      use_successors: true
      n_neighbors: 16
    transfer:
      beta2: 1.5
      n_neighbors: 16
    fvi:
      tol: 1.0e-3
      max_iter: 200
      outer_tol: 2.0e-2
      max_outer: 15
      rollout_length: 10
      sample_handling: accumulate
      stop: policy
      policy_tol: 0.02
      patience: 2
    evaluation:
      n_starts: 50                # the env's reset() states, each up to 500 steps
      monitor_starts: 30
      horizon: 500                # unused: the env's max_episode_steps rules
