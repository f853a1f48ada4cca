"""The CANopen CiA 402 drive bridge core: bus, NMT, PDO mapping, SYNC, safety (ROS-free).

:class:`DriveBridge` talks to three CiA 402 torque drives through python-can and the
``canopen`` library and offers the controller the simulator's interface: joint angles,
velocities and applied torques in, joint torque commands out, at the 1 kHz SYNC rate.
The ROS node (:mod:`delta_can.bridge_node`) is a thin shell around it.

Start-up (:meth:`DriveBridge.connect`, :meth:`DriveBridge.configure`):

1. python-can bus from (interface, channel, bitrate, extra options); one
   ``canopen.profiles.p402.BaseNode402`` per node ID, object dictionary from the EDS.
2. Per drive, NMT PRE-OPERATIONAL, then by SDO: check the drive settings against
   ``robot.yaml`` (0x6076 rated torque, 0x608F encoder resolution, 0x6091 gear ratio),
   check 0x6502 supports cyclic synchronous torque, write 0x6060 = 10 (and read 0x6061
   back), 0x6072 max torque, 0x6071 = 0, 0x1006 communication cycle period, and the PDO
   mapping (transmission type 1, i.e. synchronous, every SYNC):

   ======  =========  ===================================================
   PDO     COB-ID     content
   ======  =========  ===================================================
   RPDO1   0x200+id   controlword 0x6040 (16), target torque 0x6071 (16);
                      transmission type ``rpdo_transmission_type`` (below)
   TPDO1   0x180+id   statusword 0x6041 (16), position actual 0x6064 (32),
                      mode display 0x6061 (8)
   TPDO2   0x280+id   velocity actual 0x606C (32), torque actual 0x6077 (16)
   ======  =========  ===================================================

   (``pdo_layout="full"``, the default), or with ``pdo_layout="compact"`` one 8-byte
   TPDO1 = statusword, position actual, torque actual per drive, the velocity then being
   the bridge's difference of consecutive positions. Every other PDO disabled; then NMT
   OPERATIONAL. Bus load (worst-case bit stuffing, :func:`bus_load`): full 1060 bit per
   cycle, 106 % of 1 Mbit/s at 1 kHz, so a real 1 Mbit/s bus needs ``compact`` (745 bit,
   75 %); the in-process and udp_multicast buses have no such limit.

   ``rpdo_transmission_type`` 255 (default, asynchronous): the bridge sends RPDO1 as soon
   as a command arrives and the drive applies it on arrival, so the command answering the
   sample of SYNC k acts within cycle k (the least dead time; the simulator's lockstep has
   none). 1 (synchronous): the drive applies it at the next SYNC, a full cycle of dead time
   more, the classic CiA 402 CST timing; paper-gain TDC laws saturate with it (docs).

Cycle (:meth:`DriveBridge.step`, every ``sync_period``; the realtime thread of
:meth:`DriveBridge.start_realtime` calls it on the wall clock, tests call it directly):

1. safety checks on what arrived since the last SYNC (below);
2. the CiA 402 state machine, non-blocking: one controlword per drive per cycle along
   canopen's ``State402.TRANSITIONTABLE`` towards OPERATION ENABLED (fault reset by a
   rising edge of bit 7), or quick stop when tripped;
3. RPDO1 of every drive (controlword + target torque of the latest command), then SYNC
   (canopen's ``SyncProducer.transmit``). The drives apply the RPDO data at this SYNC and
   answer with TPDO1 + TPDO2 sampled at it; when all six have arrived the bridge emits a
   :class:`JointFeedback` stamped with the plant time of that SYNC: ``k * sync_period``
   with k the SYNC slot since :meth:`DriveBridge.start_realtime` (late slots skipped, so
   the stamps follow the wall clock on the simulator's grid, delta_common.timebase), or
   the ``stamp_ns`` given to :meth:`DriveBridge.step`.

Sending SYNC from the cycle itself (rather than ``SyncProducer.start``, a python-can
periodic task) keeps RPDOs and SYNC in a fixed order and lets one clock drive both.

Safety: commands are clamped to ``max_torque_permille`` (0x6072, also written to the
drives); non-finite commands are rejected and counted. A statusword fault bit, an EMCY
(any code but 0x00xx "error reset"), a drive leaving OPERATION ENABLED, a drive without
TPDO for longer than ``tpdo_timeout``, or no command for longer than
``command_watchdog`` (armed by the first command after start / reset) *trips* the bridge:
every drive gets quick stop (controlword 0x0002) or zero torque (``fault_reaction``), the
reason is kept for diagnostics and logged, and nothing moves again until
:meth:`DriveBridge.request_reset` (the ROS ``~/reset`` service). Reset clears drive
faults (fault-reset edge) and re-enables; the watchdog re-arms with the next command.

Times: the TPDO timeout and the command watchdog count SYNC cycles (a TPDO or a command
belongs to the cycle in which it arrived; its age at the next SYNC is the number of cycles
since, times ``sync_period``), so a late bridge cycle on a loaded machine (an *overrun*,
counted and logged) does not make the drives or the controller look late. ``now_ns`` of
:meth:`step` (monotonic in realtime mode, the cycle's nominal time in tests) times the
enable timeout and stamps the trip.

No rclpy import here.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import enum
import logging
import math
import os
import struct
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
import yaml
from canopen.profiles.p402 import BaseNode402, OperationMode, State402
from numpy.typing import ArrayLike, NDArray

from delta_can.units import DriveUnits, UnitConversionError
from delta_common.config import ConfigError
from delta_common.robot_config import RobotConfig
from delta_common.timebase import step_stamp_ns

logger = logging.getLogger("delta_can.bridge")

FloatArray = NDArray[np.float64]

# Object dictionary indices (CiA 301 / CiA 402).
OD_CYCLE_PERIOD = 0x1006
OD_ERROR_CODE = 0x603F
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_MODE = 0x6060
OD_MODE_DISPLAY = 0x6061
OD_POSITION_ACTUAL = 0x6064
OD_VELOCITY_ACTUAL = 0x606C
OD_TARGET_TORQUE = 0x6071
OD_MAX_TORQUE = 0x6072
OD_RATED_TORQUE = 0x6076
OD_TORQUE_ACTUAL = 0x6077
OD_ENCODER_RESOLUTION = 0x608F
OD_GEAR_RATIO = 0x6091
OD_SUPPORTED_MODES = 0x6502

PdoLayout = tuple[tuple[int, int, tuple[tuple[int, int], ...]], ...]
#: The PDO mapping the bridge writes: (PDO number, COB-ID base, [(index, bits)]).
RPDO_LAYOUT: PdoLayout = (
    (1, 0x200, ((OD_CONTROLWORD, 16), (OD_TARGET_TORQUE, 16))),
)
TPDO_LAYOUTS: dict[str, PdoLayout] = {
    "full": (
        (1, 0x180, ((OD_STATUSWORD, 16), (OD_POSITION_ACTUAL, 32), (OD_MODE_DISPLAY, 8))),
        (2, 0x280, ((OD_VELOCITY_ACTUAL, 32), (OD_TORQUE_ACTUAL, 16))),
    ),
    "compact": (
        (1, 0x180, ((OD_STATUSWORD, 16), (OD_POSITION_ACTUAL, 32), (OD_TORQUE_ACTUAL, 16))),
    ),
}
TPDO_LAYOUT = TPDO_LAYOUTS["full"]


def frame_bits(data_bytes: int) -> int:
    """Bits on the wire of a CAN 2.0A data frame, worst-case bit stuffing, with the IFS."""
    stuffed = 34 + 8 * data_bytes  # SOF .. CRC, where stuffing applies
    return 47 + 8 * data_bytes + (stuffed - 1) // 4


def bus_load(layout: PdoLayout, drives: int = 3, period_s: float = 1e-3,
             bitrate: int = 1_000_000) -> float:
    """Fraction of the bus one cycle takes: SYNC + RPDO1 + the TPDOs of every drive."""
    per_drive = sum(frame_bits(sum(b for _, b in e) // 8) for _, _, e in RPDO_LAYOUT)
    per_drive += sum(frame_bits(sum(b for _, b in e) // 8) for _, _, e in layout)
    return (frame_bits(0) + drives * per_drive) / (period_s * bitrate)
#: Transmission type 1: synchronous, every SYNC (CiA 301).
SYNC_EVERY_CYCLE = 1
STATUSWORD_FAULT_BIT = 0x0008
CW_FAULT_RESET = 0x0080
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT = "FAULT"
#: GIL switch interval the realtime mode sets for the process (s); CPython's default is 5 ms.
GIL_SWITCH_INTERVAL_S = 0.0002
#: Consecutive cycles with a failed CAN send before the bridge trips.
MAX_CONSECUTIVE_SEND_ERRORS = 3


class BridgeError(RuntimeError):
    """Base class of the bridge errors."""


class DriveSetupError(BridgeError):
    """A drive could not be configured (SDO failure, unsupported mode, wrong settings)."""


class DriveNotRespondingError(DriveSetupError):
    """A drive did not answer an SDO request (absent, not powered, wrong node ID/bitrate)."""


class BridgeStateError(BridgeError):
    """An operation was asked in the wrong bridge state (e.g. step before configure)."""


class CommandError(ValueError):
    """A torque command has the wrong shape (non-finite values are rejected, not raised)."""


class BridgeState(enum.Enum):
    DISCONNECTED = "disconnected"
    CONNECTED = "connected"
    CONFIGURED = "configured"
    ENABLING = "enabling"
    RUNNING = "running"
    TRIPPED = "tripped"
    CLOSED = "closed"


class FaultReaction(enum.Enum):
    QUICK_STOP = "quick_stop"
    ZERO_TORQUE = "zero_torque"


def default_eds_path() -> Path:
    """The EDS shipped with the package (``config/can/delta_drive.eds``)."""
    from delta_common.config import config_dir

    return config_dir() / "can" / "delta_drive.eds"


@dataclass(frozen=True)
class BridgeConfig:
    """Everything the bridge needs besides the units; the ROS parameters map 1:1 onto it."""

    interface: str = "virtual"
    channel: str = "delta_can"
    bitrate: int = 1_000_000
    bus_options: dict[str, Any] = field(default_factory=dict)
    node_ids: tuple[int, ...] = (1, 2, 3)
    eds_path: str = ""
    sync_period_ns: int = 1_000_000
    tpdo_timeout_ns: int = 10_000_000
    command_watchdog_ns: int = 5_000_000
    enable_timeout_ns: int = 2_000_000_000
    fault_reaction: FaultReaction = FaultReaction.QUICK_STOP
    rpdo_transmission_type: int = 255  # 255/254 asynchronous, 1..240 synchronous
    sdo_timeout_s: float = 0.3
    verify_drive_settings: str = "error"  # error | warn | off
    heartbeat_ms: int = 0  # 0x1017 written when > 0
    realtime_priority: int = 0  # SCHED_FIFO priority of the SYNC thread, 0 = normal
    pdo_layout: str = "full"  # full | compact (TPDO_LAYOUTS)

    def __post_init__(self) -> None:
        ids = tuple(int(n) for n in self.node_ids)
        if len(ids) != 3 or len(set(ids)) != 3 or not all(1 <= n <= 127 for n in ids):
            raise ConfigError(f"node_ids must be 3 distinct IDs in 1..127, got {list(ids)}")
        object.__setattr__(self, "node_ids", ids)
        for name in ("sync_period_ns", "tpdo_timeout_ns", "command_watchdog_ns",
                     "enable_timeout_ns"):
            if int(getattr(self, name)) <= 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.tpdo_timeout_ns < self.sync_period_ns:
            raise ConfigError("tpdo_timeout must be at least one SYNC period")
        if self.verify_drive_settings not in ("error", "warn", "off"):
            raise ConfigError(
                f"verify_drive_settings must be error|warn|off, got {self.verify_drive_settings}"
            )
        if not isinstance(self.fault_reaction, FaultReaction):
            try:
                object.__setattr__(self, "fault_reaction", FaultReaction(self.fault_reaction))
            except ValueError:
                raise ConfigError(
                    f"fault_reaction must be quick_stop|zero_torque, got {self.fault_reaction}"
                ) from None
        if not self.interface:
            raise ConfigError("interface must not be empty")
        if self.pdo_layout not in TPDO_LAYOUTS:
            raise ConfigError(f"pdo_layout must be one of {sorted(TPDO_LAYOUTS)}, "
                              f"got {self.pdo_layout}")
        if not (1 <= int(self.rpdo_transmission_type) <= 240
                or int(self.rpdo_transmission_type) in (254, 255)):
            raise ConfigError("rpdo_transmission_type must be 1..240, 254 or 255, got "
                              f"{self.rpdo_transmission_type}")

    @property
    def tpdo_layout(self) -> PdoLayout:
        return TPDO_LAYOUTS[self.pdo_layout]

    @property
    def rpdo_asynchronous(self) -> bool:
        return int(self.rpdo_transmission_type) >= 254

    @property
    def eds(self) -> Path:
        return Path(self.eds_path) if self.eds_path else default_eds_path()


@dataclass(frozen=True)
class TripReason:
    """Why the bridge stopped the drives."""

    kind: str  # drive_fault | emcy | drive_state | tpdo_timeout | command_watchdog |
    #            enable_timeout | bus_error
    message: str
    node_id: int | None
    cycle: int
    time_ns: int


@dataclass(frozen=True)
class JointFeedback:
    """One sample of the three joints, taken by the drives at one SYNC."""

    cycle: int
    stamp_ns: int  # the stamp clock at that SYNC (ROS time in the node)
    position: FloatArray  # rad
    velocity: FloatArray  # rad/s
    effort: FloatArray  # N*m, applied joint torque (torque actual 0x6077)
    statuswords: tuple[int, ...]


@dataclass(frozen=True)
class DriveStatus:
    """What /diagnostics shows of one drive."""

    node_id: int
    joint: int
    state: str
    statusword: int
    nmt_state: str
    controlword: int
    target_torque_permille: int
    torque_actual_permille: int
    tpdo_count: int
    tpdo_age_ns: int
    emcy_count: int
    last_emcy: str


@dataclass(frozen=True)
class BridgeStatus:
    """A snapshot of the bridge for /diagnostics."""

    state: BridgeState
    trip: TripReason | None
    last_trip: TripReason | None
    drives: tuple[DriveStatus, ...]
    cycles: int
    feedback_count: int
    incomplete_cycles: int
    commands_accepted: int
    commands_rejected: int
    commands_clamped: int
    commands_ignored_tripped: int
    trips: int
    watchdog_trips: int
    overruns: int
    send_errors: int
    sync_rate_hz: float
    sync_period_std_us: float
    sync_max_deviation_us: float
    feedback_latency_p50_us: float = math.nan
    feedback_latency_p99_us: float = math.nan
    bus_load: float = math.nan


_STRUCT_CODES = {
    (8, True): "b", (8, False): "B", (16, True): "h", (16, False): "H",
    (32, True): "i", (32, False): "I",
}


def pdo_struct(pdo_map: canopen.pdo.PdoMap) -> tuple[tuple[int, ...], struct.Struct] | None:
    """(mapped indices, little-endian ``struct``) of a PDO of whole 8/16/32-bit integers.

    The cyclic path packs and unpacks PDOs in one ``struct`` call (canopen's per-variable
    ``raw`` costs several microseconds each); None when the mapping has anything else.
    """
    codes = []
    indices = []
    for var in pdo_map:
        if not var.length:
            continue
        signed = var.od.data_type in canopen.objectdictionary.SIGNED_TYPES
        code = _STRUCT_CODES.get((var.length, signed))
        if code is None or var.offset % 8:
            return None
        codes.append(code)
        indices.append(var.index)
    return tuple(indices), struct.Struct("<" + "".join(codes))


def _no_response(exc: BaseException) -> bool:
    return isinstance(exc, canopen.SdoCommunicationError) and not isinstance(
        exc, canopen.SdoAbortedError
    )


def cia402_state(statusword: int) -> str:
    """The CiA 402 state name of a statusword (canopen's ``State402.SW_MASK``)."""
    for state, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return state
    return "UNKNOWN"


def controlword_towards_enabled(state: str, last_controlword: int) -> int:
    """The next controlword on the way to OPERATION ENABLED from ``state`` (non-blocking).

    Uses canopen's ``State402.TRANSITIONTABLE`` / ``next_state_indirect``; in FAULT it
    alternates 0x0000 / 0x0080 so that the drive sees the rising edge of fault reset.
    """
    if state == OPERATION_ENABLED:
        return State402.CW_OPERATION_ENABLED
    if state == FAULT:
        return 0x0000 if last_controlword & CW_FAULT_RESET else CW_FAULT_RESET
    if (state, OPERATION_ENABLED) in State402.TRANSITIONTABLE:
        return State402.TRANSITIONTABLE[(state, OPERATION_ENABLED)]
    following = State402.next_state_indirect(state)
    if following and (state, following) in State402.TRANSITIONTABLE:
        return State402.TRANSITIONTABLE[(state, following)]
    return State402.CW_DISABLE_VOLTAGE  # NOT READY / FAULT REACTION / UNKNOWN: wait


class _DriveLink:
    """Bridge-side state of one drive (written by the notifier thread and the cycle)."""

    def __init__(self, joint: int, node: BaseNode402) -> None:
        self.joint = joint
        self.node = node
        self.node_id = node.id
        self.statusword = 0
        self.position_counts = 0
        self.velocity_units = 0
        self.torque_actual = 0
        self.mode_display = 0
        self.tpdo_count = 0
        self.tpdo_cycle: dict[int, int] = {}  # TPDO COB-ID -> cycle it last arrived in
        self.last_tpdo_cycle = 0  # SYNC cycle in which the last TPDO arrived
        self.emcy_pending: list[canopen.emcy.EmcyError] = []
        self.emcy_count = 0
        self.last_emcy = ""
        self.controlword = 0
        self.target_torque = 0
        self.rpdo_map: canopen.pdo.PdoMap | None = None
        self.rpdo_struct: struct.Struct | None = None  # (controlword, target torque)
        self.tpdo_structs: dict[int, tuple[tuple[int, ...], struct.Struct]] = {}
        self.last_sent: tuple[int, int, int] | None = None  # (cw, torque, cycle)
        self.velocity_from_positions = False
        self.previous_position: tuple[int, int] | None = None  # (cycle, counts)
        self.callbacks_installed = False

    @property
    def state(self) -> str:
        return cia402_state(self.statusword)


class DriveBridge:
    """Three CiA 402 drives behind one joint-space interface (see the module docstring).

    Typical use::

        bridge = DriveBridge(BridgeConfig(interface="socketcan", channel="can0"), units)
        bridge.connect(); bridge.configure()
        bridge.add_feedback_callback(on_sample)   # called in the CAN receive thread
        bridge.start_realtime()                   # SYNC at 1 kHz on the wall clock
        bridge.wait_for_state(BridgeState.RUNNING, timeout=2.0)
        bridge.set_command([0.1, 0.0, -0.1])      # joint N*m, answer to each sample
        ...
        bridge.close()
    """

    def __init__(self, config: BridgeConfig, units: DriveUnits, *,
                 bus: can.BusABC | None = None) -> None:
        self.config = config
        self.units = units
        self._given_bus = bus
        self.network: canopen.Network | None = None
        self.links: list[_DriveLink] = []
        self.state = BridgeState.DISCONNECTED
        self._lock = threading.RLock()
        self._tx_lock = threading.Lock()  # RPDO data + send, from the cycle and commands
        self._state_changed = threading.Condition(self._lock)
        self._feedback_ready = threading.Condition(self._lock)
        self._feedback_callbacks: list[Callable[[JointFeedback], None]] = []
        self._trip_callbacks: list[Callable[[TripReason], None]] = []
        # cycle bookkeeping
        self._cycle = 0
        # (cycle, wall time.time() just before its SYNC, stamp) of the last SYNCs: a TPDO
        # belongs to the last SYNC sent before its CAN timestamp, however late the receive
        # thread gets to it.
        self._sync_log: collections.deque[tuple[int, float, int]] = collections.deque(maxlen=64)
        self._feedback_cycle = -1
        self._latest_feedback: JointFeedback | None = None
        self._enabling_since_ns = 0
        self._reset_requested = False
        # command
        self._command = np.zeros(3, dtype=np.int64)
        self._armed = False
        self._last_command_cycle = 0
        # safety
        self.trip: TripReason | None = None
        self.last_trip: TripReason | None = None
        # counters
        self.counters = collections.Counter()
        self._send_error_streak = 0
        self._sync_sent_ns: collections.deque[int] = collections.deque(maxlen=5000)
        # SYNC sent -> last TPDO of that cycle received, seconds (CAN timestamps)
        self._feedback_latency_s: collections.deque[float] = collections.deque(maxlen=5000)
        # realtime thread
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._stamp_origin_ns = 0
        #: Command arrival - SYNC of the sample it answers (by stamp), of the last command.
        self.last_command_latency_ns: int | None = None

    # ------------------------------------------------------------------ setup
    def connect(self) -> None:
        """Open the bus and add the three BaseNode402 nodes with the EDS dictionary."""
        if self.state is not BridgeState.DISCONNECTED:
            raise BridgeStateError(f"connect() in state {self.state.value}")
        eds = self.config.eds
        if not eds.is_file():
            raise ConfigError(f"EDS file not found: {eds}")
        network = canopen.Network(self._given_bus)
        network.NOTIFIER_CYCLE = 0.05  # quick, clean shutdown of the receive thread
        self.links = []
        for joint, node_id in enumerate(self.config.node_ids):
            node = BaseNode402(node_id, str(eds))
            node.sdo.RESPONSE_TIMEOUT = float(self.config.sdo_timeout_s)
            network.add_node(node)
            self.links.append(_DriveLink(joint, node))
        kwargs: dict[str, Any] = dict(self.config.bus_options)
        if self._given_bus is None:
            kwargs.update(interface=self.config.interface, channel=self.config.channel)
            if self.config.bitrate:
                kwargs["bitrate"] = int(self.config.bitrate)
        try:
            network.connect(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise BridgeError(
                f"cannot open CAN bus {self.config.interface}:{self.config.channel}: {exc}"
            ) from None
        self.network = network
        for link in self.links:
            link.node.emcy.add_callback(lambda err, link=link: self._on_emcy(link, err))
        self._set_state(BridgeState.CONNECTED)
        logger.info("CAN bus %s:%s open, drives %s", self.config.interface,
                    self.config.channel, list(self.config.node_ids))

    def configure(self) -> None:
        """NMT, drive checks, mode 10, max torque, PDO mapping by SDO; then NMT start."""
        if self.state is not BridgeState.CONNECTED:
            raise BridgeStateError(f"configure() in state {self.state.value}")
        for link in self.links:
            link.node.nmt.state = "PRE-OPERATIONAL"
        for link in self.links:
            self._configure_drive(link)
        for link in self.links:
            link.node.nmt.state = "OPERATIONAL"
        self._set_state(BridgeState.CONFIGURED)
        logger.info("drives configured: cyclic synchronous torque, PDOs mapped, NMT started")
        load = self.estimated_bus_load()
        if self.config.interface not in ("virtual", "udp_multicast") and load > 0.8:
            logger.warning("estimated CAN bus load %.0f %% at %d bit/s (pdo_layout %s): "
                           "use pdo_layout compact or a higher bit rate", 100 * load,
                           self.config.bitrate, self.config.pdo_layout)

    def _sdo_write(self, link: _DriveLink, index: int, value: int, what: str,
                   subindex: int | None = None) -> None:
        try:
            entry = link.node.sdo[index] if subindex is None else link.node.sdo[index][subindex]
            entry.raw = value
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError, KeyError) as exc:
            error = DriveNotRespondingError if _no_response(exc) else DriveSetupError
            raise error(
                f"node {link.node_id}: cannot write {what} (0x{index:04X}): {exc}"
            ) from None

    def _sdo_read(self, link: _DriveLink, index: int, what: str,
                  subindex: int | None = None) -> int:
        try:
            entry = link.node.sdo[index] if subindex is None else link.node.sdo[index][subindex]
            return int(entry.raw)
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError, KeyError) as exc:
            error = DriveNotRespondingError if _no_response(exc) else DriveSetupError
            raise error(
                f"node {link.node_id}: cannot read {what} (0x{index:04X}): {exc}"
            ) from None

    def _verify_drive_settings(self, link: _DriveLink) -> list[str]:
        """Compare the drive's rated torque / encoder / gear objects with robot.yaml."""
        problems: list[str] = []
        checks: list[tuple[str, Callable[[], float], float, float]] = [
            ("rated torque 0x6076 [mN*m]",
             lambda: self._sdo_read(link, OD_RATED_TORQUE, "rated torque"),
             self.units.rated_torque * 1000.0, 0.6),
            ("encoder counts per motor turn 0x608F",
             lambda: self._sdo_read(link, OD_ENCODER_RESOLUTION, "encoder", 1)
             / max(1, self._sdo_read(link, OD_ENCODER_RESOLUTION, "encoder", 2)),
             float(self.units.counts_per_rev), 1e-9),
            ("gear ratio 0x6091",
             lambda: self._sdo_read(link, OD_GEAR_RATIO, "gear ratio", 1)
             / max(1, self._sdo_read(link, OD_GEAR_RATIO, "gear ratio", 2)),
             float(self.units.gear_ratio), 1e-6),
        ]
        for name, read, expected, tolerance in checks:
            try:
                actual = read()
            except DriveNotRespondingError:
                raise  # the drive is not there (yet): not a reason to skip the check
            except DriveSetupError as exc:
                logger.warning("node %d: %s not checked (%s)", link.node_id, name, exc)
                continue
            if abs(actual - expected) > tolerance:
                problems.append(
                    f"node {link.node_id}: {name} is {actual:g}, robot.yaml says {expected:g}"
                )
        return problems

    def _configure_drive(self, link: _DriveLink) -> None:
        if self.config.verify_drive_settings != "off":
            problems = self._verify_drive_settings(link)
            level = logging.ERROR if self.config.verify_drive_settings == "error" \
                else logging.WARNING
            for text in problems:
                logger.log(level, "%s", text)
            if problems and self.config.verify_drive_settings == "error":
                raise DriveSetupError("; ".join(problems))
        supported = self._sdo_read(link, OD_SUPPORTED_MODES, "supported drive modes")
        cst_bit = OperationMode.SUPPORTED["CYCLIC SYNCHRONOUS TORQUE"]
        if not supported & cst_bit:
            raise DriveSetupError(
                f"node {link.node_id}: cyclic synchronous torque not supported "
                f"(0x6502 = 0x{supported:08X})"
            )
        self._sdo_write(link, OD_TARGET_TORQUE, 0, "target torque")
        self._sdo_write(link, OD_MAX_TORQUE, int(self.units.max_torque_permille), "max torque")
        self._sdo_write(link, OD_MODE, OperationMode.CYCLIC_SYNCHRONOUS_TORQUE,
                        "modes of operation")
        deadline = time.monotonic() + 0.5
        while (mode := self._sdo_read(link, OD_MODE_DISPLAY, "mode display")) != \
                OperationMode.CYCLIC_SYNCHRONOUS_TORQUE:
            if time.monotonic() > deadline:
                raise DriveSetupError(
                    f"node {link.node_id}: mode display 0x6061 stays {mode}, expected 10"
                )
            time.sleep(0.01)
        period_us = max(1, round(self.config.sync_period_ns / 1000))
        with contextlib.suppress(DriveSetupError):  # optional object (CiA 301)
            self._sdo_write(link, OD_CYCLE_PERIOD, period_us, "communication cycle period")
        if self.config.heartbeat_ms > 0:
            self._sdo_write(link, 0x1017, int(self.config.heartbeat_ms), "heartbeat time")
        self._map_pdos(link)

    def _map_pdos(self, link: _DriveLink) -> None:
        """Write the PDO mapping of RPDO_LAYOUT / TPDO_LAYOUT by SDO (canopen PdoMap.save)."""
        node = link.node
        try:
            node.rpdo.read()
            node.tpdo.read()
            rpdo_type = self.config.rpdo_transmission_type
            for maps, layout, trans in ((node.rpdo, RPDO_LAYOUT, rpdo_type),
                                        (node.tpdo, self.config.tpdo_layout,
                                         SYNC_EVERY_CYCLE)):
                wanted = {number: (base, entries) for number, base, entries in layout}
                for number, pdo_map in maps.map.items():
                    pdo_map.clear()
                    if number in wanted:
                        base, entries = wanted[number]
                        for index, bits in entries:
                            pdo_map.add_variable(index, 0, bits)
                        pdo_map.cob_id = base + node.id
                        pdo_map.trans_type = int(trans)
                        pdo_map.enabled = True
                    else:
                        pdo_map.enabled = False
                maps.save()
        except (canopen.SdoAbortedError, canopen.SdoCommunicationError) as exc:
            raise DriveSetupError(f"node {node.id}: PDO mapping failed: {exc}") from None
        node.setup_pdos(upload=False)  # BaseNode402: rpdo_pointers, PDO subscriptions
        for pdo_map in node.tpdo.map.values():
            # BaseNode402 caches every TPDO value through canopen's per-variable decoding
            # (~15 us per TPDO); the bridge decodes its TPDOs itself, in one struct call.
            pdo_map.callbacks = [cb for cb in pdo_map.callbacks
                                 if cb != node.on_TPDOs_update_callback]
        network = self.network
        assert network is not None
        link.rpdo_map = node.rpdo.map[1]
        layout = pdo_struct(link.rpdo_map)
        wanted = tuple(index for index, _ in RPDO_LAYOUT[0][2])
        link.rpdo_struct = layout[1] if layout is not None and layout[0] == wanted else None
        link.tpdo_structs = {}
        for number, _, _ in self.config.tpdo_layout:
            tpdo_layout = pdo_struct(node.tpdo.map[number])
            if tpdo_layout is not None:
                link.tpdo_structs[node.tpdo.map[number].cob_id] = tpdo_layout
        link.last_sent = None
        for pdo_map in node.rpdo.map.values():
            # The bridge only sends RPDOs; udp_multicast would echo them back.
            subs = network.subscribers.get(pdo_map.cob_id, [])
            if pdo_map.on_message in subs:
                network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)
        if not link.callbacks_installed:
            for pdo_map in node.tpdo.map.values():
                pdo_map.add_callback(lambda pdo_map, link=link: self._on_tpdo(link, pdo_map))
            link.callbacks_installed = True
        link.tpdo_cycle = {node.tpdo.map[n].cob_id: -1 for n, _, _ in self.config.tpdo_layout}
        link.velocity_from_positions = not any(
            index == OD_VELOCITY_ACTUAL for _, _, e in self.config.tpdo_layout for index, _ in e
        )

    def estimated_bus_load(self) -> float:
        """Worst-case fraction of the bus the cyclic traffic takes (:func:`bus_load`)."""
        return bus_load(self.config.tpdo_layout, len(self.config.node_ids),
                        self.config.sync_period_ns / 1e9, self.config.bitrate or 1_000_000)

    def pdo_mapping(self) -> dict[int, dict[str, list[tuple[int, int]]]]:
        """The mapping as the bridge configured it: node -> {'RPDO1': [(index, bits)], ...}."""
        result: dict[int, dict[str, list[tuple[int, int]]]] = {}
        for link in self.links:
            entry: dict[str, list[tuple[int, int]]] = {}
            for kind, maps in (("RPDO", link.node.rpdo), ("TPDO", link.node.tpdo)):
                for number, pdo_map in maps.map.items():
                    if pdo_map.enabled:
                        entry[f"{kind}{number}"] = [(v.index, v.length) for v in pdo_map]
            result[link.node_id] = entry
        return result

    # --------------------------------------------------------------- callbacks
    def add_feedback_callback(self, callback: Callable[[JointFeedback], None]) -> None:
        """``callback(feedback)`` once per complete SYNC sample, in the CAN receive thread."""
        self._feedback_callbacks.append(callback)

    def add_trip_callback(self, callback: Callable[[TripReason], None]) -> None:
        """``callback(reason)`` when the bridge trips (in the thread that detected it)."""
        self._trip_callbacks.append(callback)

    def _on_tpdo(self, link: _DriveLink, pdo_map: canopen.pdo.PdoMap) -> None:
        layout = link.tpdo_structs.get(pdo_map.cob_id)
        if layout is not None and len(pdo_map.data) == layout[1].size:
            values = dict(zip(layout[0], layout[1].unpack(pdo_map.data), strict=True))
        else:
            values = {var.index: var.raw for var in pdo_map if var.length}
        feedback: JointFeedback | None = None
        with self._lock:
            if OD_STATUSWORD in values:
                link.statusword = int(values[OD_STATUSWORD])
            cycle, stamp = self._cycle_of(pdo_map.timestamp)
            if OD_POSITION_ACTUAL in values:
                counts = int(values[OD_POSITION_ACTUAL])
                if link.velocity_from_positions:
                    link.velocity_units = self._differentiate(link, counts, cycle)
                link.position_counts = counts
            if OD_MODE_DISPLAY in values:
                link.mode_display = int(values[OD_MODE_DISPLAY])
            if OD_VELOCITY_ACTUAL in values:
                link.velocity_units = int(values[OD_VELOCITY_ACTUAL])
            if OD_TORQUE_ACTUAL in values:
                link.torque_actual = int(values[OD_TORQUE_ACTUAL])
            link.tpdo_count += 1
            link.last_tpdo_cycle = max(link.last_tpdo_cycle, cycle)
            link.tpdo_cycle[pdo_map.cob_id] = cycle
            if cycle > self._feedback_cycle and cycle > 0 and all(
                c == cycle for other in self.links for c in other.tpdo_cycle.values()
            ):
                if self._feedback_cycle > 0:
                    self.counters["incomplete_cycles"] += cycle - self._feedback_cycle - 1
                self._feedback_cycle = cycle
                sent = self._sync_sent_wall(cycle)
                if sent is not None and pdo_map.timestamp is not None:
                    self._feedback_latency_s.append(pdo_map.timestamp - sent)
                feedback = self._make_feedback(cycle, stamp)
                self._latest_feedback = feedback
                self.counters["feedback"] += 1
                self._feedback_ready.notify_all()
        if feedback is not None:
            for callback in self._feedback_callbacks:
                try:
                    callback(feedback)
                except Exception:  # a subscriber must not stop the bus
                    logger.exception("feedback callback failed")

    def _differentiate(self, link: _DriveLink, counts: int, cycle: int) -> int:
        """Velocity units from consecutive positions (compact layout: no 0x606C)."""
        previous = link.previous_position
        link.previous_position = (cycle, counts)
        if previous is None or cycle <= previous[0]:
            return link.velocity_units if previous is not None else 0
        dt = (cycle - previous[0]) * self.config.sync_period_ns / 1e9
        counts_per_s = (counts - previous[1]) / dt
        return round(counts_per_s * self.units.velocity_units_per_count_s)

    def _cycle_of(self, timestamp: float | None) -> tuple[int, int]:
        """(cycle, stamp) of the last SYNC sent before a CAN message timestamp.

        python-can timestamps are ``time.time()`` based for socketcan, udp_multicast and
        virtual; a timestamp far from it (a hardware clock) falls back to the current cycle.
        """
        log = self._sync_log
        if not log:
            return 0, 0
        latest = log[-1]
        if timestamp is None or abs(timestamp - latest[1]) > 1.0:
            return latest[0], latest[2]
        for cycle, sent, stamp in reversed(log):
            if sent <= timestamp:
                return cycle, stamp
        return log[0][0], log[0][2]

    def _latency_of(self, stamp_ns: int | None) -> int | None:
        """Now minus the wall time of the SYNC stamped ``stamp_ns`` (None if unknown)."""
        if stamp_ns is None:
            return None
        for _, sent, stamp in reversed(self._sync_log):
            if stamp == stamp_ns:
                return max(0, round((time.time() - sent) * 1e9))
            if stamp < stamp_ns:
                break
        return None

    def _cycle_stamp(self) -> int:
        """Stamp of the last SYNC sent (0 before the first)."""
        return self._sync_log[-1][2] if self._sync_log else 0

    def _sync_sent_wall(self, cycle: int) -> float | None:
        for logged, sent, _ in reversed(self._sync_log):
            if logged == cycle:
                return sent
        return None

    def _make_feedback(self, cycle: int, stamp_ns: int) -> JointFeedback:
        counts = [link.position_counts for link in self.links]
        velocity = [link.velocity_units for link in self.links]
        torque = [link.torque_actual for link in self.links]
        return JointFeedback(
            cycle=cycle,
            stamp_ns=stamp_ns,
            position=self.units.counts_to_joint(counts),
            velocity=self.units.velocity_to_joint(velocity),
            effort=self.units.permille_to_output_torque(torque),
            statuswords=tuple(link.statusword for link in self.links),
        )

    def _on_emcy(self, link: _DriveLink, error: canopen.emcy.EmcyError) -> None:
        with self._lock:
            link.emcy_count += 1
            link.last_emcy = f"0x{error.code:04X} {error.get_desc()}".strip()
            if error.code & 0xFF00:
                link.emcy_pending.append(error)
        logger.warning("node %d: EMCY %s (register 0x%02X)", link.node_id, link.last_emcy,
                       error.register)

    # ------------------------------------------------------------------ commands
    def set_command(self, effort: ArrayLike, stamp_ns: int | None = None) -> bool:
        """Joint torques (N*m) for the next SYNC; False if rejected (non-finite or tripped).

        Raises :class:`CommandError` for anything but three numbers.
        """
        try:
            tau = np.asarray(effort, dtype=float)
        except (TypeError, ValueError):
            raise CommandError("torque command must be 3 numbers") from None
        if tau.shape != (3,):
            raise CommandError(f"torque command needs 3 values, got shape {tau.shape}")
        if not np.all(np.isfinite(tau)):
            with self._lock:
                self.counters["commands_rejected"] += 1
            logger.warning("non-finite torque command rejected: %s", tau.tolist())
            return False
        try:
            permille, clamped = self.units.joint_torque_to_permille(tau)
        except UnitConversionError:
            with self._lock:
                self.counters["commands_rejected"] += 1
            return False
        with self._lock:
            if self.state is not BridgeState.RUNNING:
                self.counters["commands_ignored"] += 1
                return False
            self.last_command_latency_ns = self._latency_of(stamp_ns)
            self._command = permille
            self._armed = True
            self._last_command_cycle = self._cycle
            self.counters["commands_accepted"] += 1
            if clamped.any():
                self.counters["commands_clamped"] += 1
            outputs = [(link, State402.CW_OPERATION_ENABLED, int(permille[j]))
                       for j, link in enumerate(self.links)]
        if self.config.rpdo_asynchronous:
            self._send_rpdos(outputs)  # applied by the drives on arrival
        return True

    def request_reset(self) -> bool:
        """Ask for a reset of a trip (done by the next cycle); False if not tripped."""
        with self._lock:
            if self.state is not BridgeState.TRIPPED:
                return False
            self._reset_requested = True
            return True

    # ------------------------------------------------------------------ cycle
    def step(self, now_ns: int | None = None, stamp_ns: int | None = None) -> None:
        """One SYNC cycle: safety checks, state machine, RPDOs, SYNC (module docstring)."""
        if self.state in (BridgeState.DISCONNECTED, BridgeState.CONNECTED, BridgeState.CLOSED):
            raise BridgeStateError(f"step() in state {self.state.value}")
        if now_ns is None:
            now_ns = time.monotonic_ns()
        stamp = now_ns if stamp_ns is None else stamp_ns
        trips: list[TripReason] = []
        with self._lock:
            if self.state is BridgeState.CONFIGURED:
                self._begin_enabling(now_ns)
            if self._reset_requested:
                self._reset_requested = False
                self._begin_enabling(now_ns)
                logger.info("reset: re-enabling the drives")
            trip = self._check_safety(now_ns)
            if trip is not None:
                trips.append(trip)
            outputs = self._plan_outputs()
            if self.state is BridgeState.ENABLING and all(
                link.state == OPERATION_ENABLED for link in self.links
            ):
                self._set_state(BridgeState.RUNNING)
                logger.info("all drives in OPERATION ENABLED: running")
        for callback in self._trip_callbacks:
            for reason in trips:
                try:
                    callback(reason)
                except Exception:
                    logger.exception("trip callback failed")
        self._transmit(outputs, now_ns, stamp)

    def _begin_enabling(self, now_ns: int) -> None:
        self.trip = None
        self._armed = False
        self._command = np.zeros(3, dtype=np.int64)
        self._enabling_since_ns = now_ns
        for link in self.links:
            link.emcy_pending.clear()
            link.last_tpdo_cycle = self._cycle
            link.node.emcy.reset()
        self._set_state(BridgeState.ENABLING)

    def _trip(self, kind: str, message: str, node_id: int | None, now_ns: int) -> TripReason:
        reason = TripReason(kind, message, node_id, self._cycle, now_ns)
        self.trip = reason
        self.last_trip = reason
        self.counters["trips"] += 1
        if kind == "command_watchdog":
            self.counters["watchdog_trips"] += 1
        self._armed = False
        self._command = np.zeros(3, dtype=np.int64)
        self._set_state(BridgeState.TRIPPED)
        logger.error("TRIP (%s): %s -> %s on every drive; reset needed", kind, message,
                     self.config.fault_reaction.value)
        return reason

    def _check_safety(self, now_ns: int) -> TripReason | None:
        if self.state not in (BridgeState.ENABLING, BridgeState.RUNNING):
            return None
        running = self.state is BridgeState.RUNNING
        for link in self.links:
            if link.emcy_pending:
                error = link.emcy_pending[0]
                return self._trip("emcy", f"node {link.node_id} (joint {link.joint + 1}): EMCY "
                                  f"0x{error.code:04X} {error.get_desc()}", link.node_id, now_ns)
            if running and link.statusword & STATUSWORD_FAULT_BIT:
                return self._trip("drive_fault", f"node {link.node_id} (joint {link.joint + 1}):"
                                  f" fault bit in statusword 0x{link.statusword:04X}",
                                  link.node_id, now_ns)
            if running and link.state != OPERATION_ENABLED:
                return self._trip("drive_state", f"node {link.node_id} (joint {link.joint + 1})"
                                  f" left OPERATION ENABLED: {link.state}", link.node_id, now_ns)
            age = self._age_ns(link.last_tpdo_cycle)
            if age > self.config.tpdo_timeout_ns:
                return self._trip("tpdo_timeout", f"node {link.node_id} (joint {link.joint + 1}):"
                                  f" no TPDO for {age / 1e6:.1f} ms (timeout "
                                  f"{self.config.tpdo_timeout_ns / 1e6:g} ms)", link.node_id,
                                  now_ns)
        if running and self._armed:
            age = self._age_ns(self._last_command_cycle)
            if age > self.config.command_watchdog_ns:
                return self._trip("command_watchdog", f"no torque command for {age / 1e6:.1f} ms"
                                  f" (watchdog {self.config.command_watchdog_ns / 1e6:g} ms)",
                                  None, now_ns)
        if self.state is BridgeState.ENABLING and \
                now_ns - self._enabling_since_ns > self.config.enable_timeout_ns:
            states = ", ".join(f"node {link.node_id} {link.state}" for link in self.links)
            return self._trip("enable_timeout", f"drives not in OPERATION ENABLED after "
                              f"{self.config.enable_timeout_ns / 1e9:g} s: {states}", None, now_ns)
        return None

    def _age_ns(self, cycle: int) -> int:
        """Age, at the coming SYNC, of something that arrived in SYNC cycle ``cycle``.

        Counted in SYNC periods, not wall time: a late bridge cycle (an overrun, counted
        separately) does not make the drives or the controller look late.
        """
        return (self._cycle + 1 - cycle) * int(self.config.sync_period_ns)

    def _plan_outputs(self) -> list[tuple[_DriveLink, int, int]]:
        outputs = []
        for j, link in enumerate(self.links):
            if self.state is BridgeState.TRIPPED:
                torque = 0
                if self.config.fault_reaction is FaultReaction.QUICK_STOP:
                    cw = State402.CW_QUICK_STOP
                else:
                    cw = link.controlword if link.state == OPERATION_ENABLED else 0x0000
            elif self.state is BridgeState.ENABLING:
                torque = 0
                cw = controlword_towards_enabled(link.state, link.controlword)
            else:  # RUNNING
                torque = int(self._command[j]) if self._armed else 0
                cw = State402.CW_OPERATION_ENABLED
            link.controlword = cw
            link.target_torque = torque
            outputs.append((link, cw, torque))
        return outputs

    def _transmit(self, outputs: list[tuple[_DriveLink, int, int]], now_ns: int,
                  stamp_ns: int) -> None:
        network = self.network
        assert network is not None
        failed = not self._send_rpdos(outputs, skip_repeats=self.config.rpdo_asynchronous)
        with self._lock:
            self._cycle += 1
            self._sync_log.append((self._cycle, time.time(), stamp_ns))
            self.counters["cycles"] += 1
        try:
            network.sync.transmit()
            self._sync_sent_ns.append(time.monotonic_ns())
        except (can.CanError, OSError) as exc:
            failed = True
            self.counters["send_errors"] += 1
            logger.warning("SYNC failed: %s", exc)
        self._send_error_streak = self._send_error_streak + 1 if failed else 0
        if self._send_error_streak >= MAX_CONSECUTIVE_SEND_ERRORS:
            with self._lock:
                if self.state in (BridgeState.ENABLING, BridgeState.RUNNING):
                    reason = self._trip("bus_error", f"CAN send failed {self._send_error_streak}"
                                        " cycles in a row", None, now_ns)
                else:
                    reason = None
            if reason is not None:
                for callback in self._trip_callbacks:
                    callback(reason)

    def _send_rpdos(self, outputs: list[tuple[_DriveLink, int, int]],
                    skip_repeats: bool = False) -> bool:
        """Controlword + target torque into each RPDO1 and send it; False on a CAN error.

        ``skip_repeats``: do not send a drive the same values it got since the last SYNC
        (asynchronous RPDOs, already sent by :meth:`set_command`).
        """
        ok = True
        network = self.network
        with self._tx_lock:
            for link, cw, torque in outputs:
                if skip_repeats and link.last_sent == (cw, torque, self._cycle):
                    continue
                try:
                    if link.rpdo_struct is not None and network is not None:
                        network.send_message(link.rpdo_map.cob_id,
                                             link.rpdo_struct.pack(cw, torque))
                    else:
                        # BaseNode402's rpdo_pointers (its controlword setter would also
                        # send a non-periodic RPDO by itself: one frame is enough).
                        link.node.rpdo_pointers[OD_CONTROLWORD].raw = cw
                        link.node.rpdo_pointers[OD_TARGET_TORQUE].raw = torque
                        if link.rpdo_map is not None:
                            link.rpdo_map.transmit()
                    link.last_sent = (cw, torque, self._cycle)
                except (can.CanError, OSError) as exc:
                    ok = False
                    self.counters["send_errors"] += 1
                    logger.warning("RPDO to node %d failed: %s", link.node_id, exc)
        return ok

    # ------------------------------------------------------------------ waiting
    def _set_state(self, state: BridgeState) -> None:
        with self._lock:
            self.state = state
            self._state_changed.notify_all()

    def wait_for_state(self, state: BridgeState, timeout: float) -> bool:
        """Block until the bridge is in ``state`` (needs the realtime thread or steps)."""
        with self._lock:
            return self._state_changed.wait_for(lambda: self.state is state, timeout)

    def wait_for_feedback(self, cycle: int, timeout: float) -> JointFeedback | None:
        """The feedback of ``cycle`` (or a later one) once complete; None on timeout."""
        with self._lock:
            self._feedback_ready.wait_for(lambda: self._feedback_cycle >= cycle, timeout)
            feedback = self._latest_feedback
        if feedback is None or feedback.cycle < cycle:
            return None
        return feedback

    @property
    def cycle(self) -> int:
        return self._cycle

    @property
    def latest_feedback(self) -> JointFeedback | None:
        return self._latest_feedback

    # ------------------------------------------------------------------ realtime
    def start_realtime(self) -> None:
        """Run :meth:`step` every ``sync_period`` on the monotonic clock in a thread.

        Sets the process's GIL switch interval to :data:`GIL_SWITCH_INTERVAL_S` (a global
        side effect, the price of a 1 kHz Python thread next to the CAN receive thread).
        A cycle that starts a period or more late is an *overrun*: the missed slots are
        skipped (no burst of SYNCs), counted and logged.
        """
        if self.state not in (BridgeState.CONFIGURED, BridgeState.ENABLING,
                              BridgeState.RUNNING, BridgeState.TRIPPED):
            raise BridgeStateError(f"start_realtime() in state {self.state.value}")
        if self._thread is not None:
            return
        # Stamps go on after those of any earlier stepping (plant time never goes back).
        self._stamp_origin_ns = self._cycle_stamp() + int(self.config.sync_period_ns) \
            if self._sync_log else 0
        if sys.getswitchinterval() > GIL_SWITCH_INTERVAL_S:
            # A waking SYNC thread waits up to this long for the GIL held by the CAN receive
            # thread (CPython's default is 5 ms, five whole cycles).
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="delta_can_sync", daemon=True)
        self._thread.start()

    def _prepare_thread(self) -> None:
        """Timer slack 1 us (sharper sleeps) and, when asked, SCHED_FIFO."""
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            pr_set_timerslack = 29
            libc.prctl(pr_set_timerslack, 1000, 0, 0, 0)
        if self.config.realtime_priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO,
                                      os.sched_param(self.config.realtime_priority))
            except (OSError, AttributeError) as exc:
                logger.warning("SCHED_FIFO priority %d refused: %s",
                               self.config.realtime_priority, exc)

    def _run(self) -> None:
        self._prepare_thread()
        period = int(self.config.sync_period_ns)
        next_ns = time.monotonic_ns()
        start_ns = next_ns
        last_overrun_log_ns = 0
        while not self._stop.is_set():
            delay = next_ns - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay / 1e9)
            now = time.monotonic_ns()
            late = now - next_ns
            if late >= period:
                skipped = late // period
                self.counters["overruns"] += int(skipped)
                next_ns += skipped * period
                if now - last_overrun_log_ns > 1_000_000_000:
                    last_overrun_log_ns = now
                    logger.warning("SYNC cycle %.1f ms late (%d cycles skipped, %d so far)",
                                   late / 1e6, skipped, self.counters["overruns"])
            slot = (next_ns - start_ns) // period  # plant time k * h, skipped slots counted
            try:
                self.step(now_ns=now, stamp_ns=self._stamp_origin_ns + step_stamp_ns(slot, period))
            except Exception:  # keep cycling; the safety checks will trip
                logger.exception("bridge cycle failed")
            next_ns += period

    def stop_realtime(self) -> None:
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(timeout=2.0)

    # ------------------------------------------------------------------ status
    def sync_statistics(self) -> tuple[float, float, float]:
        """(rate Hz, period std us, max |period - nominal| us) of the last SYNCs sent."""
        sent = list(self._sync_sent_ns)
        if len(sent) < 3:
            return math.nan, math.nan, math.nan
        periods = np.diff(np.asarray(sent, dtype=np.int64)).astype(float)
        nominal = float(self.config.sync_period_ns)
        return (1e9 / float(np.mean(periods)), float(np.std(periods)) / 1e3,
                float(np.max(np.abs(periods - nominal))) / 1e3)

    def feedback_latency_us(self) -> tuple[float, float, float]:
        """(p50, p99, max) of SYNC sent -> the cycle's last TPDO received, microseconds."""
        samples = np.asarray(list(self._feedback_latency_s), dtype=float)
        if samples.size == 0:
            return math.nan, math.nan, math.nan
        p50, p99 = np.percentile(samples, [50, 99])
        return float(p50) * 1e6, float(p99) * 1e6, float(samples.max()) * 1e6

    def status(self) -> BridgeStatus:
        rate, std_us, max_dev_us = self.sync_statistics()
        latency = self.feedback_latency_us()
        with self._lock:
            drives = tuple(
                DriveStatus(
                    node_id=link.node_id, joint=link.joint + 1, state=link.state,
                    statusword=link.statusword,
                    nmt_state=link.node.nmt.state, controlword=link.controlword,
                    target_torque_permille=link.target_torque,
                    torque_actual_permille=link.torque_actual, tpdo_count=link.tpdo_count,
                    tpdo_age_ns=self._age_ns(link.last_tpdo_cycle),
                    emcy_count=link.emcy_count, last_emcy=link.last_emcy,
                )
                for link in self.links
            )
            c = self.counters
            return BridgeStatus(
                state=self.state, trip=self.trip, last_trip=self.last_trip, drives=drives,
                cycles=c["cycles"], feedback_count=c["feedback"],
                incomplete_cycles=c["incomplete_cycles"],
                commands_accepted=c["commands_accepted"],
                commands_rejected=c["commands_rejected"],
                commands_clamped=c["commands_clamped"],
                commands_ignored_tripped=c["commands_ignored"], trips=c["trips"],
                watchdog_trips=c["watchdog_trips"], overruns=c["overruns"],
                send_errors=c["send_errors"], sync_rate_hz=rate, sync_period_std_us=std_us,
                sync_max_deviation_us=max_dev_us, feedback_latency_p50_us=latency[0],
                feedback_latency_p99_us=latency[1], bus_load=self.estimated_bus_load(),
            )

    # ------------------------------------------------------------------ shutdown
    def close(self) -> None:
        """Stop the cycle, leave the drives torque-free (shutdown command), NMT pre-op, close."""
        self.stop_realtime()
        network = self.network
        if network is None:
            self._set_state(BridgeState.CLOSED)
            return
        if self.state in (BridgeState.ENABLING, BridgeState.RUNNING, BridgeState.TRIPPED):
            outputs = [(link, State402.CW_SHUTDOWN, 0) for link in self.links]
            with contextlib.suppress(Exception):
                self._transmit(outputs, time.monotonic_ns(), self._cycle_stamp())
        for link in self.links:
            with contextlib.suppress(Exception):
                link.node.nmt.state = "PRE-OPERATIONAL"
        self.network = None
        try:
            network.disconnect()
        except Exception:  # closing anyway
            logger.exception("CAN disconnect failed")
        self._set_state(BridgeState.CLOSED)


def config_from_mapping(params: dict[str, Any]) -> BridgeConfig:
    """:class:`BridgeConfig` from a flat mapping of ROS-parameter-like names (seconds)."""

    def ns(name: str, default: float) -> int:
        value = float(params.get(name, default))
        if not math.isfinite(value) or value <= 0:
            raise ConfigError(f"{name} must be a positive number of seconds, got {value}")
        return round(value * 1e9)

    return BridgeConfig(
        interface=str(params.get("interface", "virtual")),
        channel=str(params.get("channel", "delta_can")),
        bitrate=int(params.get("bitrate", 1_000_000)),
        bus_options=parse_bus_options(list(params.get("bus_options", []) or [])),
        node_ids=tuple(int(n) for n in params.get("node_ids", (1, 2, 3))),
        eds_path=str(params.get("eds_file", "") or ""),
        sync_period_ns=ns("sync_period", 0.001),
        tpdo_timeout_ns=ns("tpdo_timeout", 0.010),
        command_watchdog_ns=ns("command_watchdog", 0.005),
        enable_timeout_ns=ns("enable_timeout", 2.0),
        fault_reaction=FaultReaction(str(params.get("fault_reaction", "quick_stop"))),
        rpdo_transmission_type=int(params.get("rpdo_transmission_type", 255)),
        sdo_timeout_s=float(params.get("sdo_timeout", 0.3)),
        pdo_layout=str(params.get("pdo_layout", "full")),
        verify_drive_settings=str(params.get("verify_drive_settings", "error")),
        heartbeat_ms=int(params.get("heartbeat_ms", 0)),
        realtime_priority=int(params.get("realtime_priority", 0)),
    )


def units_from_mapping(robot: RobotConfig | Mapping[str, Any], params: dict[str, Any]
                       ) -> DriveUnits:
    """:class:`DriveUnits` from the robot description and the bridge's unit parameters."""
    max_permille = int(params.get("max_torque_permille", -1))
    return DriveUnits.from_robot_config(
        robot,
        compensate_efficiency=bool(params.get("compensate_gear_efficiency", False)),
        max_torque_permille=None if max_permille <= 0 else max_permille,
        velocity_units_per_count_s=float(params.get("velocity_units_per_count_s", 1.0)),
        position_offset=list(params.get("position_offset", [0.0, 0.0, 0.0])),
        direction=[float(d) for d in params.get("direction", [1, 1, 1])],
    )


def parse_bus_options(items: Sequence[str]) -> dict[str, Any]:
    """``["port=43114", "fd=false"]`` -> ``{"port": 43114, "fd": False}`` (YAML scalars)."""
    options: dict[str, Any] = {}
    for item in items:
        key, sep, value = str(item).partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"bus option '{item}' is not key=value")
        options[key.strip()] = yaml.safe_load(value) if value.strip() else ""
    return options
