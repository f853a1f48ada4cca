"""Locate and load the YAML configuration files under ``config/``.

One source of truth: the NumPy core, the nodes and the tests all read the same files.
Lookup order for the folder: ``$DELTA_TDCFOS_CONFIG``, then ``config/`` of the source
checkout (this file's grandparent), then ``share/delta_tdcfos/config`` of an ament
install (what ``colcon build`` produces). No rclpy import here.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

PACKAGE_NAME = "delta_tdcfos"


class ConfigError(ValueError):
    """A configuration file is missing, unreadable, or holds a bad value."""


def config_dir() -> Path:
    """Return the folder that holds ``robot.yaml``, ``scenarios.yaml``, ``controller.yaml``."""
    env = os.environ.get("DELTA_TDCFOS_CONFIG")
    if env:
        path = Path(env)
        if not path.is_dir():
            raise ConfigError(f"DELTA_TDCFOS_CONFIG={env} is not a folder")
        return path
    source = Path(__file__).resolve().parent.parent / "config"
    if (source / "robot.yaml").is_file():
        return source
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory(PACKAGE_NAME)) / "config"
        if share.is_dir():
            return share
    except Exception:  # ament index absent or package not installed
        pass
    raise ConfigError(
        "cannot find the config folder: set DELTA_TDCFOS_CONFIG or install the package"
    )


def config_path(name: str) -> Path:
    """Path of a file in the config folder (``name`` without a suffix: ``name.yaml``)."""
    if not Path(name).suffix:
        name += ".yaml"
    return config_dir() / name


#: The environment variable Fast DDS reads its XML profiles from.
FASTDDS_PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"


def fastdds_profile_env() -> dict[str, str]:
    """The environment that gives a node the graph's Fast DDS profile,
    ``config/fastdds_profile.xml`` (larger shared memory, dead readers dropped fast, 50 ms
    heartbeats; docs/rosbags.md). The runner, the benchmarks and the node tests start every
    node with it; a node started by hand loads it by default too
    (:func:`use_default_fastdds_profile`)."""
    return {FASTDDS_PROFILE_ENV: str(config_path("fastdds_profile.xml"))}


def use_default_fastdds_profile() -> str:
    """Before ``rclpy.init``: the project's Fast DDS profile for this process unless
    ``FASTRTPS_DEFAULT_PROFILES_FILE`` is set (the standard override; set but empty: Fast
    DDS's own defaults). Returns the file Fast DDS will read ("" for none)."""
    if FASTDDS_PROFILE_ENV not in os.environ:
        try:
            os.environ[FASTDDS_PROFILE_ENV] = str(config_path("fastdds_profile.xml"))
        except ConfigError:  # no config folder: Fast DDS's defaults
            return ""
    return os.environ[FASTDDS_PROFILE_ENV]


def load_yaml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Load a YAML mapping from ``path``; a clear :class:`ConfigError` on any failure."""
    path = Path(path)
    try:
        with path.open(encoding="utf-8") as stream:
            data = yaml.safe_load(stream)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (OSError, yaml.YAMLError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"cannot read config file {path}: {first}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} does not hold a mapping")
    return data


def load_robot(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The robot description (``config/robot.yaml`` unless ``path`` is given)."""
    return load_yaml(path or config_path("robot"))


def load_scenarios(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The path and scenarios (``config/scenarios.yaml`` unless ``path`` is given)."""
    return load_yaml(path or config_path("scenarios"))


def load_ros_parameters(path: str | os.PathLike[str], node_name: str) -> dict[str, Any]:
    """The ``ros__parameters`` of ``node_name`` (or ``/**``) in a ROS 2 params file."""
    data = load_yaml(path)
    for key in (node_name, f"/{node_name}", "/**"):
        section = data.get(key)
        if isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict):
            return dict(section["ros__parameters"])
    raise ConfigError(f"{path}: no ros__parameters for node '{node_name}'")

