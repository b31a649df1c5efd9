"""One house style, and the layers of the package.

The formatter and linter are configured in ruff.toml (99 columns, as ament_flake8).
The layers, and what each may import from the package:

    core      numpy/scipy/yaml only: no ROS, no other layer
    ros       core
    bag       core, ros
    nodes     core, ros
    commands  (the top-level modules: cli, launch, table1, ...) anything

No module reaches into another module's private names (``_name``), and every public
function and method has type hints.
"""

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "cst_ros"
LAYERS = {"core": set(), "ros": {"core"}, "bag": {"core", "ros"}, "nodes": {"core", "ros"}}
ROS_PACKAGES = {
    "rclpy",
    "rosidl_runtime_py",
    "rosbags",
    "mcap_ros2",
    "std_msgs",
    "std_srvs",
    "sensor_msgs",
    "rcl_interfaces",
    "builtin_interfaces",
    "diagnostic_msgs",
    "service_msgs",
    "launch",
    "launch_ros",
}


def ruff(*args):
    exe = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if exe is None:
        pytest.fail("ruff is not installed: pip install -e '.[test]' (it is a test dependency)")
    return subprocess.run([exe, *args], cwd=ROOT, capture_output=True, text=True)


def test_every_file_is_formatted():
    out = ruff("format", "--check", "--diff", ".")
    assert out.returncode == 0, "run `ruff format .`:\n" + out.stdout[-4000:] + out.stderr


def test_the_linter_finds_nothing():
    out = ruff("check", "--output-format", "concise", ".")
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr


def layer_of(module):
    parts = module.split(".")
    if parts[0] != "cst_ros":
        return None
    return parts[1] if len(parts) >= 2 and parts[1] in LAYERS else "commands"


def imports(path):
    """(imported module, imported names, line) for every import in ``path``."""
    module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, (), node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")[: -node.level]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            yield name, tuple(a.name for a in node.names), node.lineno


def package_modules():
    return sorted(PACKAGE.rglob("*.py"))


def test_each_layer_imports_only_the_layers_below_it():
    wrong = []
    for path in package_modules():
        layer = layer_of(".".join(path.relative_to(ROOT).with_suffix("").parts))
        if layer == "commands":
            continue
        for name, names, line in imports(path):
            # `from cst_ros import x` imports the module cst_ros.x
            targets = [f"{name}.{n}" for n in names] if name == "cst_ros" else [name]
            for target in targets:
                other = layer_of(target)
                if other is not None and other != layer and other not in LAYERS[layer]:
                    wrong.append(f"{path.relative_to(ROOT)}:{line}: {layer} imports {target}")
                if layer == "core" and target.split(".")[0] in ROS_PACKAGES:
                    wrong.append(f"{path.relative_to(ROOT)}:{line}: core imports ROS ({target})")
    assert not wrong, "\n".join(wrong)


def test_no_module_uses_another_modules_private_names():
    wrong = []
    for path in package_modules():
        tree = ast.parse(path.read_text(), str(path))
        aliases = {}
        for name, names, line in imports(path):
            if name.startswith("cst_ros"):
                wrong += [
                    f"{path.relative_to(ROOT)}:{line}: imports {name}.{n}"
                    for n in names
                    if n.startswith("_") and not n.startswith("__")
                ]
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                for alias in node.names:
                    if (getattr(node, "module", None) or alias.name).startswith("cst_ros"):
                        aliases[alias.asname or alias.name.split(".")[0]] = True
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
            ):
                wrong.append(
                    f"{path.relative_to(ROOT)}:{node.lineno}: uses {node.value.id}.{node.attr}"
                )
    assert not wrong, "\n".join(wrong)


def import_graph():
    """{module: the package modules it imports}, every import counted: at the top, in a
    function or under TYPE_CHECKING (a cycle through any of them is still a cycle)."""
    modules = {".".join(p.relative_to(ROOT).with_suffix("").parts): p for p in package_modules()}
    modules = {m.removesuffix(".__init__"): p for m, p in modules.items()}

    def resolve(name):  # the module `name` is, or the one it is an attribute of
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name

    graph = {}
    for module, path in modules.items():
        deps = set()
        for name, names, _ in imports(path):
            for target in [name, *(f"{name}.{n}" for n in names)]:
                dep = resolve(target)
                if dep and dep != module:
                    deps.add(dep)
        graph[module] = deps
    return graph


def import_cycles(graph):
    """The strongly connected components of more than one module (Tarjan), sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def test_no_package_module_is_on_an_import_cycle():
    # layers are only real without cycles (imports inside functions count: the nodes'
    # option check imported every node module from nodes.common, which they all import)
    cycles = import_cycles(import_graph())
    assert not cycles, "\n".join(" <-> ".join(c) for c in cycles)


def test_every_public_function_has_type_hints():
    missing = [m for path in package_modules() for m in missing_hints(path)]
    assert not missing, "\n".join(missing)


def missing_hints(path):
    """Public functions and methods of ``path`` without a type hint on a parameter or the
    return (public: no leading underscore, at module level or in a public class)."""
    out = []

    def check(fn, owner):
        where = f"{path.relative_to(ROOT)}:{fn.lineno}: {owner}{fn.name}"
        args = fn.args
        params = args.posonlyargs + args.args + args.kwonlyargs
        if owner and params and params[0].arg in ("self", "cls"):
            params = params[1:]
        params += [a for a in (args.vararg, args.kwarg) if a is not None]
        out.extend(f"{where}: parameter {a.arg}" for a in params if a.annotation is None)
        if fn.returns is None and fn.name != "__init__":
            out.append(f"{where}: return")

    def public(name):
        return not name.startswith("_") or name == "__init__"

    tree = ast.parse(path.read_text(), str(path))
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and public(node.name):
            check(node, "")
        elif isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
            for item in node.body:
                if isinstance(item, ast.FunctionDef | ast.AsyncFunctionDef) and public(item.name):
                    check(item, node.name + ".")
    return out


if __name__ == "__main__":
    # python test/test_style.py FILE...: the public functions that still lack type hints
    found = [m for f in sys.argv[1:] for m in missing_hints(Path(f).resolve())]
    print("\n".join(found) or "every public function has type hints")
    sys.exit(1 if found else 0)
