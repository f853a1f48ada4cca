"""The ament_python layout: colcon build installs what ``ros2 run`` needs."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGE = "delta_tdcfos"


def _console_scripts() -> list[str]:
    text = (REPO / "setup.py").read_text()
    return re.findall(r'"(\w+) = [\w.]+:\w+"', text)


def test_package_xml_is_format_3_ament_python() -> None:
    root = ET.parse(REPO / "package.xml").getroot()
    assert root.tag == "package" and root.get("format") == "3"
    assert root.findtext("name") == PACKAGE
    assert root.find("export/build_type").text == "ament_python"
    depends = {e.text for e in root.findall("exec_depend")}
    for needed in ("rclpy", "sensor_msgs", "trajectory_msgs", "geometry_msgs",
                   "diagnostic_msgs", "rosgraph_msgs", "python3-numpy", "python3-yaml"):
        assert needed in depends, needed


def test_layout_of_the_repository() -> None:
    for path in ("package.xml", "setup.py", "setup.cfg", f"resource/{PACKAGE}", "README.md",
                 "delta_control/__init__.py", "delta_sim/__init__.py",
                 "delta_traj/__init__.py", "test"):
        assert (REPO / path).exists(), path
    cfg = (REPO / "setup.cfg").read_text()
    assert f"install_scripts=$base/lib/{PACKAGE}" in cfg


def test_every_config_number_is_tagged_paper_or_assumption() -> None:
    number = re.compile(r":\s*\[?-?\d")
    for name in ("robot.yaml", "robot_hardware_like.yaml", "scenarios.yaml",
                 "experiment.yaml"):
        for lineno, line in enumerate((REPO / "config" / name).read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if number.search(code):
                assert "[paper" in line or "[assumption" in line, f"{name}:{lineno}: {line}"


@pytest.mark.nodes
@pytest.mark.slow
def test_colcon_build_installs_console_scripts_and_ament_index(tmp_path: Path) -> None:
    colcon = Path(sys.executable).with_name("colcon")
    if not colcon.exists():
        pytest.fail("colcon is not installed in the environment (requirements.txt)")
    src = tmp_path / "ws" / "src" / PACKAGE
    ignore = shutil.ignore_patterns(".venv", ".git", "build", "install", "log", "runs",
                                    "__pycache__", "*.egg-info", ".pytest_cache")
    shutil.copytree(REPO, src, ignore=ignore)
    ws = tmp_path / "ws"
    result = subprocess.run([str(colcon), "build", "--base-paths", "src"], cwd=ws,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    lib = ws / "install" / PACKAGE / "lib" / PACKAGE
    scripts = _console_scripts()
    assert len(scripts) >= 8
    for script in scripts:
        assert (lib / script).is_file(), f"{script} not installed in {lib}"
        assert os.access(lib / script, os.X_OK)
    share = ws / "install" / PACKAGE / "share" / PACKAGE
    assert (share / "config" / "robot.yaml").is_file()
    site = next((ws / "install" / PACKAGE / "lib").glob("python3*/site-packages"))
    probe = (
        "from ament_index_python.packages import get_package_share_directory as g;"
        "import delta_common.config as c, delta_traj;"
        f"print(g('{PACKAGE}')); print(c.config_dir()); print(delta_traj.__file__)"
    )
    env = dict(os.environ, AMENT_PREFIX_PATH=str(ws / "install" / PACKAGE),
               PYTHONPATH=str(site))
    env.pop("DELTA_TDCFOS_CONFIG", None)
    out = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    share_dir, cfg_dir, module = out.stdout.split()
    assert Path(share_dir) == share
    assert Path(cfg_dir) == share / "config"
    assert str(site) in module
