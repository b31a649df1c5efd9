"""The ament_python package is complete: package.xml, setup.py/cfg, shims, launch file."""

import ast
import importlib
import os
import re
import xml.etree.ElementTree as ET

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _setup_entry_points():
    tree = ast.parse(open(os.path.join(ROOT, "setup.py")).read())
    nodes = next(
        n
        for n in ast.walk(tree)
        if isinstance(n, ast.Assign) and getattr(n.targets[0], "id", "") == "NODES"
    )
    return ast.literal_eval(nodes.value)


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
    assert "def generate_launch_description" in text and "from cst_ros.launch import GRAPH" in text
    from cst_ros.launch import GRAPH

    assert {g[1] for g in GRAPH} <= set(_setup_entry_points())
