"""`ros2 launch cst_ros cst_ros.launch.py [experiment:=mass_spring] [samples:=1000] [seed:=0]`

The same graph as `cst-ros launch` (cst_ros.launch.graph.GRAPH): two simulators, the mapper,
the transfer node and four FVI learners, all reading config/<experiment>.yaml (or
``experiment:=/path/to/file.yaml``).
Unlike `cst-ros launch` it does not record, print the result table or stop by itself:
echo /target/fvi_transfer/result, /target/fvi_no_transfer/result and
/target/fvi_uniform/result, then Ctrl-C.  An experiment without a file ends the launch
at once, and a node that exits with an error ends it with exit code 1 (one line each:
"Caught exception in launch ...: <reason>").  ``drive:=SECONDS`` (or ``drive_steps:=N``)
adds the controller (controller_node): after the target arms it drives the target's live
system for SECONDS per leg (an episodic task: one whole episode), pi_tr and then the best
policy, both from the same reset state, and latches the result on
/target/controller/drive.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

from cst_ros.launch.graph import CONTROLLER, GRAPH
from cst_ros.ros.shutdown import SIGINT_GRACE_S
from launch import LaunchDescription


def _params_file(experiment: str) -> str:
    """The experiment's file: a path, or a name under the package's config/."""
    if experiment.endswith(".yaml") and os.path.isfile(experiment):
        return os.path.abspath(experiment)
    config = os.path.join(get_package_share_directory("cst_ros"), "config")
    path = os.path.join(config, f"{experiment}.yaml")
    if not os.path.isfile(path):
        names = sorted(f[:-5] for f in os.listdir(config) if f.endswith(".yaml"))
        raise RuntimeError(
            f"experiment:={experiment}: no such experiment file; one of {', '.join(names)} "
            f"or the path of a .yaml file"
        )
    return path


def _on_exit(event, context):
    # a node that fails (not one stopped by the launch's own shutdown) ends the launch
    # with a non-zero exit code: launch returns 1 for an exception raised here
    if event.returncode not in (0, None) and not context.is_shutdown:
        raise RuntimeError(
            f"{event.action.name} (pid {event.pid}) exited with code {event.returncode}; "
            f"its last log line says why"
        )


def _graph(context):
    params_file = _params_file(LaunchConfiguration("experiment").perform(context))
    overrides = {
        "samples": ParameterValue(LaunchConfiguration("samples"), value_type=int),
        "seed": ParameterValue(LaunchConfiguration("seed"), value_type=int),
        "run_id": LaunchConfiguration("run_id"),
    }
    drive = LaunchConfiguration("drive").perform(context)
    steps = LaunchConfiguration("drive_steps").perform(context)
    try:
        drive_seconds = float(drive)
    except ValueError:
        raise RuntimeError(f"drive:={drive}: expected seconds (a number >= 0)") from None
    if not 0 <= drive_seconds <= 3600:
        raise RuntimeError(f"drive:={drive}: expected seconds in [0, 3600]")
    try:
        drive_steps = int(steps)
    except ValueError:
        raise RuntimeError(f"drive_steps:={steps}: expected a whole number >= 0") from None
    if not 0 <= drive_steps <= 10**6:
        raise RuntimeError(f"drive_steps:={steps}: expected steps in [0, 10^6]")
    if drive_seconds and drive_steps:
        raise RuntimeError("drive:= and drive_steps:=: give one of them")
    graph = [*GRAPH, CONTROLLER] if drive_seconds or drive_steps else GRAPH
    driving = {"drive_seconds": drive_seconds, "drive_steps": drive_steps}
    nodes = [
        Node(
            package="cst_ros",
            executable=module,
            namespace=ns.strip("/") or None,
            name=name,
            parameters=[
                params_file,
                {**extra, **overrides} | (driving if module == "controller_node" else {}),
            ],
            output="screen",
            # a node's whole stop is bounded to fit in it (cst_ros.ros.shutdown)
            sigterm_timeout=str(SIGINT_GRACE_S),
        )
        for _, module, ns, name, extra in graph
    ]
    return [*nodes, RegisterEventHandler(OnProcessExit(on_exit=_on_exit))]


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "experiment",
                default_value="mass_spring",
                description="an experiment under config/ (e.g. mass_spring) or a .yaml path",
            ),
            DeclareLaunchArgument("samples", default_value="1000", description="n target samples"),
            DeclareLaunchArgument("seed", default_value="0", description="seed of the run"),
            DeclareLaunchArgument(
                "run_id",
                default_value="ros2-launch",
                description="run id copied into every result JSON",
            ),
            DeclareLaunchArgument(
                "drive",
                default_value="0",
                description="seconds: after the target arms, the controller drives the "
                "target's live system this long per leg (pi_tr, then the best policy), "
                "both from the same reset state; 0: no controller (unless drive_steps)",
            ),
            DeclareLaunchArgument(
                "drive_steps",
                default_value="0",
                description="as drive, in control steps per leg (an episodic task: whole "
                "episodes either way)",
            ),
            OpaqueFunction(function=_graph),
        ]
    )
