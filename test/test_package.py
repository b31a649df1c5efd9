"""The ament_python package is complete: package.xml, setup.py/cfg, shims, launch file."""

import importlib
import os
import re
import xml.etree.ElementTree as ET

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _setup_entry_points():
    from cst_ros.run import NODES  # setup.py's console scripts come from this table

    return dict(NODES)


def test_the_installed_console_scripts_are_the_node_table_and_cst_ros_run_starts_each():
    from importlib.metadata import entry_points

    installed = {e.name: e.value for e in entry_points(group="console_scripts")}
    for name, target in _setup_entry_points().items():
        assert installed.get(name) == target, f"console script {name}: {installed.get(name)}"
    assert installed.get("cst-ros") == "cst_ros.cli:main"
    from cst_ros import run

    for name, target in run.NODES.items():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), f"cst-ros run {name}"


def test_package_xml_is_format_3_ament_python_and_declares_every_ros_dependency():
    root = ET.parse(os.path.join(ROOT, "package.xml")).getroot()
    assert root.get("format") == "3" and root.findtext("name") == "cst_ros"
    assert root.find("export/build_type").text == "ament_python"
    declared = {e.text for e in root.findall("exec_depend")}
    used = set()
    for dirpath, _, files in os.walk(os.path.join(ROOT, "cst_ros")):
        for f in files:
            if f.endswith(".py"):
                text = open(os.path.join(dirpath, f)).read()
                used |= set(re.findall(r"^\s*from (\w+)\.(?:msg|srv) import", text, re.M))
                if re.search(r"^\s*(import rclpy|from rclpy)", text, re.M):
                    used.add("rclpy")
    assert used <= declared, f"used but not in package.xml: {sorted(used - declared)}"
    assert {"python3-numpy", "python3-scipy"} <= declared


def test_console_scripts_import_and_every_node_has_a_ros2_run_shim():
    cfg = open(os.path.join(ROOT, "setup.cfg")).read()
    assert "install_scripts=$base/lib/cst_ros" in cfg and "script_dir=$base/lib/cst_ros" in cfg
    assert os.path.isfile(os.path.join(ROOT, "resource", "cst_ros"))
    for name, target in _setup_entry_points().items():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), target
        shim = os.path.join(ROOT, "scripts", "ros2_run", name)
        assert os.access(shim, os.X_OK), f"{shim} missing or not executable"
        assert f"-m {module} " in open(shim).read(), f"{shim} does not run {module}"


def test_the_ros2_launch_file_describes_the_same_graph():
    text = open(os.path.join(ROOT, "launch", "cst_ros.launch.py")).read()
    assert (
        "def generate_launch_description" in text
        and "from cst_ros.launch.graph import CONTROLLER, GRAPH" in text
    )
    from cst_ros.launch.graph import GRAPH

    assert {g[1] for g in GRAPH} <= set(_setup_entry_points())
