"""The bridge's configuration has one source (issue 14 item 4, issue 17 item 5).

config/can_bridge.yaml holds every default, BridgeConfig's fields are the parameters, the
node's ParamSpec table is generated from them, and the cross-field checks live in one
place. config/can_bridge_hardware.yaml has the same keys, for real drives.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from delta_can.cia import TPDO_LAYOUTS, bus_load
from delta_can.config import (
    NODE_NAME,
    BridgeConfig,
    bridge_param_specs,
    default_config_path,
    field_names,
    hardware_config_path,
    units_from_config,
)
from delta_can.units import peak_torque_permille
from delta_common.config import ConfigError, load_robot

ROBOT = load_robot()


def _file_params(path: Path) -> dict:
    return yaml.safe_load(path.read_text())[NODE_NAME]["ros__parameters"]


@pytest.mark.parametrize("path", [default_config_path(), hardware_config_path()],
                         ids=["simulated", "hardware"])
def test_every_parameter_is_in_the_file_and_nothing_else(path: Path) -> None:
    assert sorted(_file_params(path)) == sorted(field_names())
    BridgeConfig.load(path)  # and the values pass every check


def test_param_specs_are_generated_from_the_fields_with_the_yaml_defaults() -> None:
    params = _file_params(default_config_path())
    specs = {spec.name: spec for spec in bridge_param_specs()}
    assert sorted(specs) == sorted(field_names())
    for name, spec in specs.items():
        expected = params[name]
        if spec.param_kind.value == "string[]" and not expected:
            expected = [""]
        assert spec.default == expected, name
        assert spec.read_only and spec.description, name
    assert specs["sync_source"].choices == ("bridge_thread", "kernel", "drive")
    assert specs["node_ids"].length == 3 and specs["node_ids"].range == (1, 127)


def test_a_changed_yaml_default_reaches_the_parameter_table(tmp_path: Path) -> None:
    data = yaml.safe_load(default_config_path().read_text())
    data[NODE_NAME]["ros__parameters"]["tpdo_timeout"] = 0.02
    data[NODE_NAME]["ros__parameters"]["interface"] = "virtual"
    path = tmp_path / "bridge.yaml"
    path.write_text(yaml.safe_dump(data))
    config = BridgeConfig.load(path)
    specs = {spec.name: spec for spec in bridge_param_specs(config)}
    assert specs["tpdo_timeout"].default == 0.02 and specs["interface"].default == "virtual"
    assert config.tpdo_timeout_ns == 20_000_000
    del data[NODE_NAME]["ros__parameters"]["stall_timeout"]
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="stall_timeout"):
        BridgeConfig.load(path)


@pytest.mark.parametrize(("changes", "match"), [
    ({"node_ids": [1, 1, 2]}, "distinct"),
    ({"node_ids": [1, 2]}, "node_ids"),
    ({"master_node_id": 2}, "master_node_id"),
    ({"tpdo_timeout": 0.0005}, "tpdo_timeout"),
    ({"stall_timeout": 0.0015}, "stall_timeout"),
    ({"rpdo_transmission_type": 250}, "rpdo_transmission_type"),
    ({"consumer_heartbeat_time": 0.015}, "twice heartbeat_period"),
    ({"consumer_heartbeat_time": 0.0505}, "whole milliseconds"),
    ({"heartbeat_period": 0.0}, "needs the bridge's heartbeat"),
    ({"sync_source": "drive", "sync_producer_node": 9}, "sync_producer_node"),
    ({"sync_source": "ptp"}, "sync_source"),
    ({"direction": [1.0, 0.5, 1.0]}, "direction"),
    ({"virtual_drives": True}, "virtual_drives needs interface virtual"),
    ({"interface": "socketcan", "pdo_layout": "full"}, "pdo_layout full needs 106 %"),
    ({"i2t_limit_permille": 2000, "max_torque_permille": 1500}, "i2t_limit_permille"),
    ({"bus_options": ["port"]}, "key=value"),
    ({"stop_reaction": "coast"}, "stop_reaction"),
    ({"soft_start_target": [1.0, 1.0]}, "soft_start_target"),
    ({"velocity_limit": float("nan")}, "velocity_limit"),
    ({"lamda": 1}, "unknown bridge parameter 'lamda'"),
    ({"sync_pacing": "command"}, "sync_pacing command needs virtual_drives"),
    ({"sync_pacing": "command", "virtual_drives": True, "interface": "virtual",
      "pacing_timeout": 0.6}, "must exceed pacing_timeout"),
])
def test_bad_values_are_refused_with_the_parameter_named(changes: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        BridgeConfig.load(**changes)


def test_replace_checks_again() -> None:
    config = BridgeConfig.load()
    assert config.replace(sync_period=0.002).sync_period_ns == 2_000_000
    with pytest.raises(ConfigError, match="tpdo_timeout"):
        config.replace(sync_period=0.02)
    assert dataclasses.asdict(config)["node_ids"] == (1, 2, 3)


def test_hardware_file_is_set_for_real_drives() -> None:
    hw = BridgeConfig.load(hardware_config_path())
    assert (hw.interface, hw.channel, hw.pdo_layout) == ("socketcan", "can0", "compact")
    assert hw.sync_source == "kernel" and not hw.virtual_drives
    assert hw.i2t_limit_permille == 1000 and hw.max_torque_permille == -1
    assert 0 < hw.consumer_heartbeat_time <= 0.05 and hw.abort_connection_option == 3
    assert bus_load(TPDO_LAYOUTS[hw.pdo_layout], 3, hw.sync_period, 1_000_000,
                    hw.heartbeat_period) < 0.8
    sim = BridgeConfig.load()
    assert sim.interface == "udp_multicast" and sim.pdo_layout == "full"


def test_peak_clamp_per_mille_of_the_drives_rated_torque() -> None:
    # 8 A * 0.0235 N*m/A = 0.188 N*m: 6.5x the rated 0.0288 N*m (units.py says so too).
    assert peak_torque_permille(ROBOT, 0.0288) == 6527
    units = units_from_config(ROBOT, BridgeConfig.load(), rated_torque=0.029)  # 0x6076 = 29
    assert units.max_torque_permille == 6482
    assert units.max_joint_torque == pytest.approx(0.188 * 12, rel=2e-3)
