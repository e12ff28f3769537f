"""The package is a valid ament_python package, installs its CLI, and keeps ROS out of the core."""
from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import cyberloc_ros

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "cyberloc_ros"


def _entry_points() -> list[str]:
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and getattr(node.targets[0], "id", "") == "NODE_ENTRY_POINTS":
            return [ast.literal_eval(e) for e in node.value.elts]  # type: ignore[attr-defined]
    raise AssertionError("setup.py has no NODE_ENTRY_POINTS")


def test_package_xml_is_format_3_ament_python_with_its_dependencies() -> None:
    root = ET.parse(ROOT / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == "cyberloc_ros"
    assert root.find("export/build_type").text == "ament_python"  # type: ignore[union-attr]
    deps = {e.text for e in root if e.tag in ("exec_depend", "depend", "test_depend")}
    for ros_dep in ("rclpy", "std_msgs", "sensor_msgs", "geometry_msgs", "nav_msgs", "diagnostic_msgs",
                    "rosgraph_msgs"):
        assert ros_dep in deps
    for py_dep in ("numpy", "opencv", "onnxruntime", "gtsam", "pulp", "rosbags", "mcap", "pytest"):
        assert any(py_dep in (d or "") for d in deps), py_dep
    assert root.findtext("version") == cyberloc_ros.__version__


def test_ament_resource_marker_and_setup_cfg_exist() -> None:
    assert (ROOT / "resource" / "cyberloc_ros").is_file()
    assert "install_scripts=$base/lib/cyberloc_ros" in (ROOT / "setup.cfg").read_text()


def test_every_node_module_with_a_main_has_an_entry_point() -> None:
    targets = {ep.split("=")[1].strip() for ep in _entry_points()}
    for path in (PKG / "nodes").glob("*.py"):
        if path.name != "__init__.py" and "def main(" in path.read_text():
            assert f"cyberloc_ros.nodes.{path.stem}:main" in targets, path.name
    for target in targets:
        module = target.split(":")[0]
        assert (ROOT / (module.replace(".", "/") + ".py")).is_file(), target


def test_cli_help_runs() -> None:
    out = subprocess.run([sys.executable, "-m", "cyberloc_ros.cli", "--help"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert "usage: cyberloc" in out.stdout


def test_installed_console_script_runs() -> None:
    script = Path(sys.executable).parent / "cyberloc"
    out = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and cyberloc_ros.__version__ in out.stdout


def test_core_modules_import_without_rclpy_or_message_packages() -> None:
    core = sorted(
        ".".join(p.relative_to(ROOT).with_suffix("").parts)
        for p in PKG.rglob("*.py")
        if "nodes" not in p.relative_to(PKG).parts
    )
    core = [m.removesuffix(".__init__") for m in core]
    core += [".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
             for p in (ROOT / "msg_bridges").glob("*.py")]
    code = textwrap.dedent(f"""
        import importlib, importlib.abc, sys
        BLOCKED = ("rclpy", "std_msgs", "sensor_msgs", "geometry_msgs", "nav_msgs", "diagnostic_msgs",
                   "rosgraph_msgs", "builtin_interfaces")
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"{{name}} is blocked: core modules must not import ROS")
        sys.meta_path.insert(0, Block())
        for m in {core!r}:
            importlib.import_module(m)
        leaked = [m for m in sys.modules if m.split(".")[0] in BLOCKED]
        assert not leaked, leaked
        print("ok", len({core!r}))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=ROOT, env={**os.environ})
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok")


def test_core_import_guard_catches_a_ros_import() -> None:
    code = textwrap.dedent("""
        import importlib.abc, sys
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] == "rclpy":
                    raise ImportError("blocked")
        sys.meta_path.insert(0, Block())
        import rclpy
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "blocked" in out.stderr
