"""cst_ros: an ament_python package, installable by colcon and by pip."""

import ast
import os
from glob import glob

from setuptools import find_packages, setup

package_name = "cst_ros"


def _nodes():
    # The executables have one home, cst_ros/run.py's NODES (`cst-ros run` uses it too);
    # read as a literal, so that building does not import the package.
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "cst_ros", "run.py")
    with open(path, encoding="utf-8") as f:
        tree = ast.parse(f.read())
    for node in tree.body:
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "NODES":
            return ast.literal_eval(node.value)
    raise RuntimeError(f"{path}: no NODES table")


NODES = _nodes()

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
        ("share/" + package_name + "/msg_docs", glob("msg_docs/*.md")),
        # pip ignores setup.cfg's install_scripts: these shims let `ros2 run` find the nodes
        ("lib/" + package_name, glob("scripts/ros2_run/*")),
    ],
    python_requires=">=3.10",
    install_requires=["numpy", "scipy", "pyyaml", "mcap>=1.1", "zstandard", "rosbags>=0.11,<0.12"],
    extras_require={
        # The ROS 2 Jazzy wheels for a plain venv; a ROS install provides rclpy from apt.
        "ros": ["ros-jazzy-rclpy[fastrtps]==7.1.6", "ros-jazzy-common-interfaces==5.3.6"],
        # gymnasium's classic-control envs as tasks (kind "gymnasium:<env id>"); no rendering
        "gym": ["gymnasium>=1.0,<2"],
        "test": [
            "pytest",
            "pytest-xdist>=3.5,<4",  # make test's workers (the graph tests mostly wait)
            "mcap-ros2-support>=0.5",
            "hypothesis",
            "ruff==0.17.7",
            "gymnasium>=1.0,<2",
        ],
        "plot": ["matplotlib"],
    },
    zip_safe=True,
    maintainer="cst_ros maintainers",
    maintainer_email="cst_ros@example.com",
    description="Common subspace transfer for RL tasks as a ROS 2 transfer service",
    license="Apache-2.0",
    entry_points={
        "console_scripts": ["cst-ros = cst_ros.cli:main"]
        + [f"{name} = {target}" for name, target in NODES.items()],
    },
)
