"""`ros2 launch cst_ros cst_ros.launch.py [experiment:=mass_spring] [samples:=1000] [seed:=0]`

The same graph as `cst-ros launch` (cst_ros.launch.GRAPH): two simulators, the mapper,
the transfer node and four FVI learners, all reading config/<experiment>.yaml.
Unlike `cst-ros launch` it does not record, print the result table or stop by itself:
echo /target/fvi_transfer/result, /target/fvi_no_transfer/result and
/target/fvi_uniform/result, then Ctrl-C.
"""

from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue
from launch_ros.substitutions import FindPackageShare

from cst_ros.launch import GRAPH
from launch import LaunchDescription


def generate_launch_description():
    # launch 3.4 cannot normalize a nested list inside PathJoinSubstitution ("Failed to
    # normalize given item of type list"): the ".yaml" suffix is concatenated outside it.
    params_file = [
        PathJoinSubstitution(
            [FindPackageShare("cst_ros"), "config", LaunchConfiguration("experiment")]
        ),
        ".yaml",
    ]
    overrides = {
        "samples": ParameterValue(LaunchConfiguration("samples"), value_type=int),
        "seed": ParameterValue(LaunchConfiguration("seed"), value_type=int),
        "run_id": LaunchConfiguration("run_id"),
    }
    nodes = [
        Node(
            package="cst_ros",
            executable=module,
            namespace=ns.strip("/") or None,
            name=name,
            parameters=[params_file, {**extra, **overrides}],
            output="screen",
        )
        for _, module, ns, name, extra in GRAPH
    ]
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "experiment",
                default_value="mass_spring",
                description="mass_spring or pendulum_cartpole",
            ),
            DeclareLaunchArgument("samples", default_value="1000", description="n target samples"),
            DeclareLaunchArgument("seed", default_value="0", description="seed of the run"),
            DeclareLaunchArgument(
                "run_id",
                default_value="ros2-launch",
                description="run id copied into every result JSON",
            ),
            *nodes,
        ]
    )
