"""The bridge's configuration: one typed, validated :class:`BridgeConfig` (ROS-free).

One source of truth for every parameter of ``delta_can_bridge``:

* the **defaults** live in ``config/can_bridge.yaml`` (the simulated drives on this
  machine); ``config/can_bridge_hardware.yaml`` is the same set for three real drives on
  SocketCAN. Nothing in Python repeats a default;
* the **fields** of :class:`BridgeConfig` are the ROS parameter names, in ROS units
  (seconds, rad, N*m, per mille); each field's metadata is its parameter row
  (description, range or choices, array length, unit), from which
  :func:`bridge_param_specs` generates the node's ``ParamSpec`` table;
* the **checks**: each value against its row (:class:`delta_common.ros_params.ParamSpec`,
  the same code that validates the ROS parameters), then the cross-field checks, all in
  :meth:`BridgeConfig.__post_init__`. A bad value raises :class:`ConfigError` naming it.

Build one with :meth:`BridgeConfig.load` (defaults file + overrides) or
:meth:`BridgeConfig.from_mapping`; :meth:`BridgeConfig.replace` gives a checked copy.
:func:`units_from_config` turns the unit parameters and the robot description into
:class:`delta_can.units.DriveUnits`. No rclpy import here.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from delta_can.units import DriveUnits, peak_torque_permille
from delta_common.config import ConfigError, config_path, load_ros_parameters
from delta_common.robot_config import RobotConfig, as_robot_config
from delta_common.ros_params import ParamKind, ParamSpec, ParamSpecError

NODE_NAME = "delta_can_bridge"
#: Parameters of the node that are not bridge settings (declared by the node itself).
NODE_ONLY_PARAMETERS = ("qos_depth",)
#: python-can interfaces without a physical bus (no bandwidth, no bit timing).
SOFTWARE_INTERFACES = ("virtual", "udp_multicast")
SYNC_SOURCES = ("bridge_thread", "kernel", "drive")
STOP_REACTIONS = ("quick_stop", "hold")
#: 0x6007 abort connection option code (CiA 402): what a drive does on a heartbeat loss.
ABORT_CONNECTION_OPTIONS = {0: "no action", 1: "fault", 2: "disable voltage", 3: "quick stop"}


def _param(description: str, kind: ParamKind, *, range: tuple[float, float] | None = None,
           choices: tuple[str, ...] | None = None, length: int | None = None,
           unit: str = "") -> Any:
    """A :class:`BridgeConfig` field: no Python default, its parameter row as metadata."""
    return field(metadata={"param": {"description": description, "kind": kind,
                                     "range": range, "choices": choices, "length": length,
                                     "unit": unit}})


_S = ParamKind.STR
_I = ParamKind.INT
_F = ParamKind.FLOAT
_B = ParamKind.BOOL


@dataclass(frozen=True)
class BridgeConfig:
    """Every parameter of the bridge (module docstring); defaults in config/can_bridge.yaml."""

    # -- bus ------------------------------------------------------------------------------
    interface: str = _param("python-can interface (socketcan, pcan, kvaser, virtual, "
                            "udp_multicast, ...)", _S)
    channel: str = _param("python-can channel (can0, PCAN_USBBUS1, a multicast group, ...)",
                          _S)
    bitrate: int = _param("CAN bit rate, 0 = leave the interface's setting (socketcan: "
                          "set by `ip link`)", _I, range=(0, 8_000_000), unit="bit/s")
    bus_options: tuple[str, ...] = _param("extra python-can bus arguments as key=value "
                                          "strings (e.g. port=43114); empty strings are "
                                          "ignored", ParamKind.STR_ARRAY)
    node_ids: tuple[int, ...] = _param("CANopen node IDs of the drives of joint_1..3",
                                       ParamKind.INT_ARRAY, range=(1, 127), length=3)
    eds_file: str = _param("object dictionary of the drives ('' = the shipped "
                           "config/can/delta_drive.eds)", _S)
    robot_config: str = _param("robot.yaml ('' = the shipped config)", _S)
    # -- SYNC and timing ------------------------------------------------------------------
    sync_source: str = _param("who sends SYNC: bridge_thread = the bridge's own 1 kHz "
                              "thread; kernel = python-can send_periodic (socketcan: the "
                              "kernel's broadcast manager); drive = a drive as SYNC "
                              "producer (0x1005 bit 30)", _S, choices=SYNC_SOURCES)
    sync_producer_node: int = _param("sync_source drive: node ID of the SYNC producer "
                                     "(0 = the first of node_ids)", _I, range=(0, 127))
    sync_period: float = _param("SYNC period = control period", _F, range=(1e-4, 0.1),
                                unit="s")
    sync_pacing: str = _param("wall_clock = SYNC every sync_period; command = with "
                              "virtual_drives only: the next SYNC waits for the command "
                              "answering the last sample (enabling and soft start: for "
                              "the drives' TPDOs of the last SYNC), at most pacing_timeout;"
                              " the lockstep simulator's timing over CAN", _S,
                              choices=("wall_clock", "command"))
    pacing_timeout: float = _param("sync_pacing command: the longest wait for an answer "
                                   "(or the TPDOs)", _F,
                                   range=(1e-3, 10.0), unit="s")
    tpdo_timeout: float = _param("trip when a drive's TPDOs are missing this long (counted "
                                 "in SYNC cycles)", _F, range=(1e-4, 10.0), unit="s")
    command_watchdog: float = _param("trip when no /effort_command came this long (armed by "
                                     "the first command; counted in SYNC cycles)", _F,
                                     range=(1e-4, 10.0), unit="s")
    stall_timeout: float = _param("trip when no bridge cycle ran this long on the wall "
                                  "clock (a stalled host, a lost SYNC), whatever the cycle "
                                  "count says", _F, range=(1e-3, 10.0), unit="s")
    enable_timeout: float = _param("trip when the drives are not in OPERATION ENABLED this "
                                   "long after start or reset", _F, range=(0.01, 60.0),
                                   unit="s")
    startup_timeout: float = _param("keep trying to configure the drives (SDO) this long "
                                    "at start", _F, range=(0.0, 600.0), unit="s")
    rpdo_transmission_type: int = _param("RPDO1 transmission type: 255/254 = applied on "
                                         "arrival (sent at once per command), 1..240 = "
                                         "applied at the next SYNC (one cycle of delay)",
                                         _I, range=(1, 255))
    pdo_layout: str = _param("TPDOs: full = TPDO1 statusword+position+mode, TPDO2 "
                             "velocity+torque (106 % of 1 Mbit/s at 1 kHz); compact = one "
                             "8-byte TPDO, velocity from positions (75 %)", _S,
                             choices=("full", "compact"))
    sdo_timeout: float = _param("SDO response timeout", _F, range=(0.01, 10.0), unit="s")
    realtime_priority: int = _param("SCHED_FIFO priority of the node's process (every "
                                    "thread; the core alone: its SYNC thread), 0 = normal",
                                    _I, range=(0, 98))
    # -- drive checks -----------------------------------------------------------------------
    verify_drive_settings: str = _param("compare 0x6076/0x608F/0x6091 with robot.yaml at "
                                        "start", _S, choices=("error", "warn", "off"))
    vendor_id: int = _param("expected 0x1018:1 vendor ID of every drive, -1 = not checked",
                            _I, range=(-1, 0xFFFFFFFF))
    product_code: int = _param("expected 0x1018:2 product code of every drive, -1 = not "
                               "checked", _I, range=(-1, 0xFFFFFFFF))
    # -- fail-safes and stopping --------------------------------------------------------------
    master_node_id: int = _param("node ID of the bridge's own heartbeat (COB-ID 0x700+id)",
                                 _I, range=(1, 127))
    heartbeat_period: float = _param("period of the bridge's heartbeat, sent by its cycle "
                                     "(0 = none)", _F, range=(0.0, 10.0), unit="s")
    consumer_heartbeat_time: float = _param("0x1016 written to every drive: the drive "
                                            "reacts (0x6007) when the bridge's heartbeat "
                                            "is missing this long (0 = not written)", _F,
                                            range=(0.0, 65.535), unit="s")
    abort_connection_option: int = _param("0x6007 written to every drive: reaction to a "
                                          "heartbeat loss (0 none, 1 fault, 2 disable "
                                          "voltage, 3 quick stop)", _I, range=(0, 3))
    drive_heartbeat_period: float = _param("0x1017 producer heartbeat written to the drives "
                                           "(0 = leave the drive's setting)", _F,
                                           range=(0.0, 65.535), unit="s")
    stop_reaction: str = _param("what a trip does: quick_stop = every drive quick stop "
                                "(the arms fall); hold = the bridge holds the last pose "
                                "with its PD (only trips that leave the drives and feedback "
                                "sound: command watchdog, stall), else quick stop", _S,
                                choices=STOP_REACTIONS)
    stop_confirm_timeout: float = _param("how long a stop waits for every statusword to "
                                         "read QUICK STOP ACTIVE or SWITCH ON DISABLED", _F,
                                         range=(0.01, 10.0), unit="s")
    hold_stiffness: float = _param("PD of the hold, the soft start and the bring-up: "
                                   "stiffness", _F, range=(0.0, 1e4), unit="N*m/rad")
    hold_damping: float = _param("PD damping", _F, range=(0.0, 1e3), unit="N*m*s/rad")
    hold_integral: float = _param("integral gain of the hold (removes the gravity offset)",
                                  _F, range=(0.0, 1e5), unit="N*m/(rad*s)")
    # -- torque and units ---------------------------------------------------------------------
    compensate_gear_efficiency: bool = _param("divide commands by gear.efficiency (false: "
                                              "the simulator's nominal conversion)", _B)
    max_torque_permille: int = _param("torque clamp and 0x6072, per mille of the drive's "
                                      "rated torque (0x6076); -1 = the peak torque "
                                      "peak_current * K_t of robot.yaml", _I,
                                      range=(-1, 32767))
    i2t_limit_permille: int = _param("I2t (rms) limit: when the filtered square of the "
                                     "torque exceeds this torque squared, the clamp folds "
                                     "back to it (0 = off)", _I, range=(0, 32767))
    i2t_time_constant: float = _param("time constant of the I2t filter (the winding's "
                                      "thermal time constant)", _F, range=(0.01, 3600.0),
                                      unit="s")
    velocity_units_per_count_s: float = _param("0x606C velocity units per motor count/s",
                                               _F, range=(1e-9, 1e9))
    position_offset: tuple[float, ...] = _param("joint angle at encoder count 0 (homing)",
                                                ParamKind.FLOAT_ARRAY, range=(-10.0, 10.0),
                                                length=3, unit="rad")
    direction: tuple[float, ...] = _param("+1 or -1: sign of motor counts and torque per "
                                          "joint", ParamKind.FLOAT_ARRAY, range=(-1.0, 1.0),
                                          length=3)
    joint_limit_margin: float = _param("trip when a joint leaves robot.yaml's joint_limits "
                                       "by more than this (running)", _F, range=(0.0, 10.0),
                                       unit="rad")
    velocity_limit: float = _param("trip when a joint is faster than this; <= 0 = "
                                   "joint_limits.max_velocity of robot.yaml", _F,
                                   range=(-1.0, 1e4), unit="rad/s")
    # -- start ------------------------------------------------------------------------------
    soft_start: bool = _param("after enabling, move from the measured pose to "
                              "soft_start_target with the PD before publishing states", _B)
    soft_start_speed: float = _param("largest joint speed of the soft start ramp", _F,
                                     range=(1e-3, 10.0), unit="rad/s")
    soft_start_to_path_start: bool = _param("the soft start goes to the trajectory's first "
                                            "point (inverse kinematics of the path start "
                                            "in scenarios.yaml); false: soft_start_target",
                                            _B)
    soft_start_target: tuple[float, ...] = _param("soft start goal when "
                                                  "soft_start_to_path_start is false",
                                                  ParamKind.FLOAT_ARRAY, range=(-10.0, 10.0),
                                                  length=3, unit="rad")
    soft_start_tolerance: float = _param("the soft start ends when every joint is this "
                                         "close to the target", _F, range=(1e-5, 1.0),
                                         unit="rad")
    bringup: bool = _param("bring-up: enable one drive at a time at bringup_torque, report "
                           "direction, counts per radian and the offset needed, then exit",
                           _B)
    bringup_torque: float = _param("bring-up: joint torque that lifts an arm against "
                                   "gravity", _F, range=(0.0, 100.0), unit="N*m")
    bringup_speed: float = _param("bring-up: joint speed of the lift and the lowering", _F,
                                  range=(0.01, 10.0), unit="rad/s")
    bringup_timeout: float = _param("bring-up: longest phase", _F, range=(0.1, 600.0),
                                    unit="s")
    # -- simulated drives (tests and demos) ----------------------------------------------------
    virtual_drives: bool = _param("host three simulated drives in this process on the "
                                  "python-can virtual bus (tests and demos only; needs "
                                  "interface virtual); their plant steps once per SYNC and "
                                  "samples are stamped with the SYNC count", _B)
    virtual_plant: str = _param("plant of the hosted simulated drives", _S,
                                choices=("independent", "pybullet"))
    virtual_q0_path_start: bool = _param("the hosted simulated drives start at the path "
                                         "start; false: virtual_q0", _B)
    virtual_q0: tuple[float, ...] = _param("initial joint angles of the hosted simulated "
                                           "drives when virtual_q0_path_start is false",
                                           ParamKind.FLOAT_ARRAY, range=(-10.0, 10.0),
                                           length=3, unit="rad")
    expected_subscribers: int = _param("before the first SYNC, wait for this many "
                                       "/joint_states readers and an /effort_command "
                                       "publisher, then 1 s (0 = start at once), as the "
                                       "simulator does", _I, range=(0, 100))
    diagnostics_period: float = _param("period of the /diagnostics report", _F,
                                       range=(0.05, 60.0), unit="s")

    # ------------------------------------------------------------------ checks
    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = _check_field(f, getattr(self, f.name))
            object.__setattr__(self, f.name, value)
        self._check_cross_fields()

    def _check_cross_fields(self) -> None:
        """The checks that involve more than one parameter (the only place for them)."""
        from delta_can.bridge import TPDO_LAYOUTS, bus_load

        problems: list[str] = []
        ids = self.node_ids
        if len(set(ids)) != 3:
            problems.append(f"node_ids must be 3 distinct IDs, got {list(ids)}")
        if self.master_node_id in ids:
            problems.append(f"master_node_id {self.master_node_id} is also a drive's "
                            f"node ID {list(ids)}")
        if not (1 <= self.rpdo_transmission_type <= 240
                or self.rpdo_transmission_type in (254, 255)):
            problems.append("rpdo_transmission_type must be 1..240 (synchronous) or 254/255 "
                            f"(asynchronous), got {self.rpdo_transmission_type}")
        for name in ("tpdo_timeout", "command_watchdog"):
            if getattr(self, name) < self.sync_period:
                problems.append(f"{name} ({getattr(self, name)} s) must be at least one "
                                f"sync_period ({self.sync_period} s)")
        if self.stall_timeout < 2 * self.sync_period:
            problems.append(f"stall_timeout ({self.stall_timeout} s) must be at least two "
                            f"sync_periods ({2 * self.sync_period} s)")
        if self.sync_source == "drive" and self.sync_producer_node not in (0, *ids):
            problems.append(f"sync_producer_node {self.sync_producer_node} is not one of "
                            f"node_ids {list(ids)}")
        if self.consumer_heartbeat_time > 0:
            if self.heartbeat_period <= 0:
                problems.append("consumer_heartbeat_time needs the bridge's heartbeat "
                                "(heartbeat_period > 0)")
            elif self.consumer_heartbeat_time < 2 * self.heartbeat_period:
                problems.append(f"consumer_heartbeat_time ({self.consumer_heartbeat_time} s)"
                                " must be at least twice heartbeat_period "
                                f"({self.heartbeat_period} s)")
            if abs(self.consumer_heartbeat_time * 1000 - round(
                    self.consumer_heartbeat_time * 1000)) > 1e-6:
                problems.append("consumer_heartbeat_time must be whole milliseconds (0x1016)")
        if abs(self.drive_heartbeat_period * 1000 - round(self.drive_heartbeat_period * 1000)) \
                > 1e-6:
            problems.append("drive_heartbeat_period must be whole milliseconds (0x1017)")
        if not all(d in (-1.0, 1.0) for d in self.direction):
            problems.append(f"direction entries must be +1 or -1, got {list(self.direction)}")
        if self.i2t_limit_permille and self.max_torque_permille != -1 and \
                self.i2t_limit_permille > self.max_torque_permille:
            problems.append(f"i2t_limit_permille ({self.i2t_limit_permille}) above "
                            f"max_torque_permille ({self.max_torque_permille})")
        if self.sync_pacing == "command" and not (self.virtual_drives
                                                   and self.sync_source == "bridge_thread"):
            problems.append("sync_pacing command needs virtual_drives and sync_source "
                            "bridge_thread (a real drive's plant does not wait)")
        if self.sync_pacing == "command" and self.stall_timeout <= self.pacing_timeout:
            problems.append(f"stall_timeout ({self.stall_timeout} s) must exceed pacing_timeout "
                            f"({self.pacing_timeout} s)")
        if self.virtual_drives and self.interface != "virtual":
            problems.append(f"virtual_drives needs interface virtual, got {self.interface}")
        if self.bringup and self.stop_reaction == "hold":
            problems.append("bringup runs with stop_reaction quick_stop")
        try:
            self.bus_kwargs  # noqa: B018 - parse check
        except ConfigError as exc:
            problems.append(str(exc))
        if self.interface not in SOFTWARE_INTERFACES:
            load = bus_load(TPDO_LAYOUTS[self.pdo_layout], 3, self.sync_period,
                            self.bitrate or 1_000_000)
            if load > 1.0:
                problems.append(f"pdo_layout {self.pdo_layout} needs {100 * load:.0f} % of "
                                f"the {self.bitrate or 1_000_000} bit/s bus at "
                                f"{1 / self.sync_period:g} Hz: use pdo_layout compact")
        if problems:
            raise ConfigError("bridge configuration: " + "; ".join(problems))

    # ------------------------------------------------------------------ construction
    @classmethod
    def load(cls, path: str | os.PathLike[str] | None = None, **overrides: Any) -> BridgeConfig:
        """The parameters of a params file (default config/can_bridge.yaml) + overrides."""
        return cls.from_mapping(overrides, defaults_path=path)

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any], *,
                     defaults_path: str | os.PathLike[str] | None = None) -> BridgeConfig:
        """Fields from ``mapping``, the rest from the defaults file.

        Keys that are neither fields nor :data:`NODE_ONLY_PARAMETERS` are an error (a typo
        must not fall back to a default silently).
        """
        names = field_names()
        unknown = sorted(k for k in mapping if k not in names and k not in NODE_ONLY_PARAMETERS)
        if unknown:
            raise ConfigError(f"unknown bridge parameter '{unknown[0]}' (known: "
                              f"{', '.join(sorted(names))})")
        values = defaults_mapping(defaults_path)
        values.update({k: v for k, v in mapping.items() if k in names})
        return cls(**values)

    def replace(self, **changes: Any) -> BridgeConfig:
        """A checked copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_ros_parameters(self) -> dict[str, Any]:
        """Plain values (lists for the arrays) as ROS parameters and YAML hold them."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    # ------------------------------------------------------------------ derived
    def _ns(self, seconds: float) -> int:
        return round(seconds * 1e9)

    @property
    def sync_period_ns(self) -> int:
        return self._ns(self.sync_period)

    @property
    def tpdo_timeout_ns(self) -> int:
        return self._ns(self.tpdo_timeout)

    @property
    def command_watchdog_ns(self) -> int:
        return self._ns(self.command_watchdog)

    @property
    def stall_timeout_ns(self) -> int:
        return self._ns(self.stall_timeout)

    @property
    def enable_timeout_ns(self) -> int:
        return self._ns(self.enable_timeout)

    @property
    def rpdo_asynchronous(self) -> bool:
        return self.rpdo_transmission_type >= 254

    @property
    def software_bus(self) -> bool:
        """True for buses without bandwidth (virtual, udp_multicast)."""
        return self.interface in SOFTWARE_INTERFACES

    @property
    def sync_producer(self) -> int:
        """Node ID of the SYNC-producing drive (sync_source drive)."""
        return self.sync_producer_node or self.node_ids[0]

    @property
    def bus_kwargs(self) -> dict[str, Any]:
        """``bus_options`` parsed: ``["port=43114"]`` -> ``{"port": 43114}``."""
        return parse_bus_options([s for s in self.bus_options if str(s).strip()])

    @property
    def eds(self) -> Path:
        from delta_common.config import config_dir

        return Path(self.eds_file) if self.eds_file else config_dir() / "can" / \
            "delta_drive.eds"


def _check_field(f: dataclasses.Field[Any], value: Any) -> Any:
    """``value`` checked and coerced by the field's parameter row (tuples for arrays)."""
    meta = f.metadata["param"]
    if isinstance(value, tuple):
        value = list(value)
    try:
        spec = ParamSpec(f.name, value, meta["description"], range=meta["range"],
                         choices=meta["choices"], length=meta["length"], unit=meta["unit"],
                         kind=meta["kind"])
    except ParamSpecError as exc:
        raise ConfigError(str(exc).removeprefix("default rejected: ")) from None
    checked = spec.default
    return tuple(checked) if isinstance(checked, list) else checked


def field_names() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(BridgeConfig))


def default_config_path() -> Path:
    """config/can_bridge.yaml: the defaults of every bridge parameter."""
    return config_path("can_bridge")


def hardware_config_path() -> Path:
    """config/can_bridge_hardware.yaml: the same parameters for real drives on SocketCAN."""
    return config_path("can_bridge_hardware")


def defaults_mapping(path: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """The ``delta_can_bridge`` ros__parameters of a params file; every field must be there."""
    file_path = Path(path) if path is not None else default_config_path()
    params = load_ros_parameters(file_path, NODE_NAME)
    missing = [name for name in field_names() if name not in params]
    if missing:
        raise ConfigError(f"{file_path}: no value for bridge parameter(s) {', '.join(missing)}")
    return {k: v for k, v in params.items() if k not in NODE_ONLY_PARAMETERS}


def bridge_param_specs(defaults: BridgeConfig | None = None) -> tuple[ParamSpec, ...]:
    """The node's parameter table, generated from the fields; defaults from the YAML."""
    config = defaults if defaults is not None else BridgeConfig.load()
    values = config.to_ros_parameters()
    specs = []
    for f in dataclasses.fields(BridgeConfig):
        meta = f.metadata["param"]
        default = values[f.name]
        kind = meta["kind"]
        if kind is ParamKind.STR_ARRAY and not default:
            default = [""]  # ROS cannot type an empty array given on the command line
        specs.append(ParamSpec(f.name, default, meta["description"], range=meta["range"],
                               choices=meta["choices"], length=meta["length"],
                               unit=meta["unit"], kind=kind, read_only=True))
    return tuple(specs)


def parse_bus_options(items: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``["port=43114", "fd=false"]`` -> ``{"port": 43114, "fd": False}`` (YAML scalars)."""
    options: dict[str, Any] = {}
    for item in items:
        key, sep, value = str(item).partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"bus option '{item}' is not key=value")
        options[key.strip()] = yaml.safe_load(value) if value.strip() else ""
    return options


def units_from_config(robot: RobotConfig | Mapping[str, Any], config: BridgeConfig, *,
                      rated_torque: float | None = None) -> DriveUnits:
    """:class:`DriveUnits` from robot.yaml and the bridge's unit parameters.

    ``rated_torque`` (N*m) is what the drive's 0x6076 holds, read at configuration; the
    per mille of 0x6071/0x6077 are of that value. Without it, robot.yaml's
    ``motor.rated_torque``.
    """
    cfg = as_robot_config(robot)
    rated = float(rated_torque) if rated_torque is not None else cfg.motor.rated_torque
    max_permille = config.max_torque_permille
    if max_permille <= 0:
        max_permille = peak_torque_permille(cfg, rated)
    units = DriveUnits.from_robot_config(
        cfg, compensate_efficiency=config.compensate_gear_efficiency,
        max_torque_permille=int(max_permille),
        velocity_units_per_count_s=config.velocity_units_per_count_s,
        position_offset=list(config.position_offset), direction=list(config.direction))
    return dataclasses.replace(units, rated_torque=rated) if rated_torque is not None \
        else units
