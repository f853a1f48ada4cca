"""The mathematics lives in plain NumPy modules: none of them imports rclpy (issue 14 item 6).

Each module is imported in a fresh interpreter (an import already made by another test
would hide a leak), which then reports every module under ``rclpy`` and every ROS message
package it holds. The runtime packages never import a test fixture (``test/support``).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

#: The NumPy cores (kinematics, trajectory, fractional, TDE, laws, metrics, plant, actuator,
#: bag analysis, CAN bridge core) and the ROS-free modules they build on.
CORE_MODULES = (
    "delta_traj.kinematics",
    "delta_traj.trajectory",
    "delta_control.fractional",
    "delta_control.tde",
    "delta_control.laws",
    "delta_control.metrics",
    "delta_sim.plant",
    "delta_sim.actuator",
    "delta_sim.model",
    "delta_bag.analysis",
    "delta_can.bridge",
    "delta_can.units",
    "delta_common.cdr",
    "delta_common.robot_config",
    "delta_common.stop",
    "delta_common.node_main",
    "delta_experiment.headless",
)

#: ROS packages that would come with rclpy (message types, the client library).
ROS_PREFIXES = ("rclpy", "rcl_interfaces", "sensor_msgs", "std_msgs", "builtin_interfaces",
                "trajectory_msgs", "geometry_msgs", "rosgraph_msgs", "rpyutils")

PROBE = """
import importlib, json, sys
importlib.import_module(sys.argv[1])
ros = sorted(m for m in sys.modules if m.split(".")[0] in sys.argv[2].split(","))
print(json.dumps(ros))
"""


def _ros_modules_after_import(module: str) -> list[str]:
    done = subprocess.run([sys.executable, "-c", PROBE, module, ",".join(ROS_PREFIXES)],
                          capture_output=True, text=True, cwd=REPO, timeout=120, check=False)
    assert done.returncode == 0, f"import {module} failed:\n{done.stderr}"
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.nodes
def test_numpy_cores_import_no_rclpy() -> None:
    with ThreadPoolExecutor(max_workers=4) as pool:
        found = dict(zip(CORE_MODULES, pool.map(_ros_modules_after_import, CORE_MODULES),
                         strict=True))
    leaks = {m: ros for m, ros in found.items() if ros}
    assert not leaks, f"ROS modules imported by a NumPy core: {leaks}"


RUNTIME_PACKAGES = ("delta_bag", "delta_can", "delta_common", "delta_control",
                    "delta_experiment", "delta_sim", "delta_traj", "delta_viz")


def _imported_names(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names.add(node.module)
    return names


@pytest.mark.parametrize("package", RUNTIME_PACKAGES)
def test_runtime_packages_import_no_test_fixture(package: str) -> None:
    fixtures = {p.stem for p in (REPO / "test" / "support").glob("*.py")} - {"__init__"}
    # the fixtures as tests import them, where they lived before, and the bench's access
    forbidden = {"support", "delta_bench.fixtures"} | {f"{pkg}.{name}" for pkg in
                                                       RUNTIME_PACKAGES for name in fixtures}
    offenders = {}
    for path in sorted((REPO / package).rglob("*.py")):
        bad = {n for n in _imported_names(path)
               if n in forbidden or n.split(".")[0] == "support"}
        if bad:
            offenders[str(path.relative_to(REPO))] = sorted(bad)
    assert not offenders, offenders
