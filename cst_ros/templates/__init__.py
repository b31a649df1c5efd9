"""What `cst-ros task new NAME` writes: ``task_template.py`` (a System subclass that passes
`cst-ros task check` as written; the class and kind renamed) and ``EXPERIMENT`` (an
experiment file from a built-in source task to it, which runs as written)."""

# string.Template: $module, $cls. Sizes for a first run in seconds, not the paper's.
EXPERIMENT = """\
# An experiment of your own: the project's inverted pendulum (source, a task it can already
# control) -> $cls of $module.py (target, your task), written by `cst-ros task new`.
# A ROS 2 parameter file: every node of `cst-ros launch` reads it, and so do
# `cst-ros table1 / speedup`. It overrides the defaults of cst_ros/core/config.py, where
# every parameter's unit, range and description are (an unknown key is an error). The
# schema of a new pair: docs/tasks.md ("An experiment file for a new pair").
#   cst-ros task check <this file>                         # both tasks against the contract
#   cst-ros table1 --experiment <this file> --seeds 2
#   cst-ros launch <this file> --drive 5                   # as ROS 2 nodes, recorded, driven
/**:
  ros__parameters:
    experiment: $module       # the name tables, bags and plots show
    seed: 0                   # node graph: seed of every random stream of the run
    samples: 1000             # node graph: n target samples (table1 / speedup set their own)
    gamma: 0.8                # discount of Algorithms 1 and 4
    source:
      system:                 # the task the agent already controls (a built-in here)
        kind: inverted_pendulum
        actions: [-15.0, -1.0, 0.0, 1.0, 15.0]   # N m
        dt: 0.1               # s
      subspace: [theta, omega]  # its common-subspace variables, paired in order with the
                                # target's below (same count; chi maps between them)
      features: angle         # Phi of its FVI (docs/features.md)
      fvi_samples: 3000       # samples of pi1*'s own FVI
      sample_handling: replace
      stop: psi
    target:
      system:                 # your task: "<module>:<Class>", imported from this folder
        kind: "$module:$cls"
        # any constructor parameter of $cls may be set here (`-p target.system.NAME:=...`
        # on a node); the others keep the class's defaults
        dt: 0.1               # s
      subspace: [theta, omega]  # its common-subspace variables
      features: angle         # Phi of the target's FVI: angle for angles, quadratic for
                              # positions and velocities (docs/features.md)
    mapping:                  # Algorithm 2 (chi)
      beta1: 0.9              # largest matched distance, in the subspace's units
      subspace: given         # given: the lists above; auto: found from the transitions
      n_neighbors: 16
    transfer:                 # Algorithm 3 (pi_tr)
      beta2: 1.5              # largest accepted successor distance, in source-state units
      n_neighbors: 16
    fvi:                      # Algorithm 4
      max_outer: 8            # re-sampling rounds at most
      rollout_length: 10      # states per roll-out
    evaluation:
      n_starts: 200           # evaluation start states (uniform in the target's box)
      monitor_starts: 100     # states watched after every round
      horizon: 50             # control steps per evaluation roll-out
"""
