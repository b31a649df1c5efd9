"""`cst-ros launch`: the whole transfer pipeline as separate node processes.

Where each job lives:

- :mod:`~cst_ros.launch.graph`: the node table (no ROS import: the ros2 launch file,
  the benches and the bag tools read it);
- :mod:`~cst_ros.launch.args` and :mod:`~cst_ros.launch.inputs`: the command line, and
  what is refused before any process starts (the experiment file is read there, once);
- :mod:`~cst_ros.launch.monitor`: the launch's own ROS node, which watches the run;
  :mod:`~cst_ros.launch.watch`: what it shares with a joined host's node;
- :mod:`~cst_ros.launch.lead` and :mod:`~cst_ros.launch.hosts`: the lead's run, and a
  host that joins it (``--join``);
- :mod:`~cst_ros.launch.report`: the result table, ``--json``, the bag's check;
- :mod:`~cst_ros.launch.console`: what the console shows (``--verbose`` / ``--quiet``), the
  nodes' logs in ``runs/<name>/logs/``;
- :mod:`~cst_ros.launch.main`: ``main(argv)``, the entry point; :mod:`~cst_ros.launch.errors`:
  the one-line error and exit code 1.
"""
