"""The CANopen CiA 402 drive bridge core: bus, NMT, PDO mapping, SYNC, fail-safes (ROS-free).

:class:`DriveBridge` talks to three CiA 402 torque drives through python-can and the
``canopen`` library and offers the controller the simulator's interface: joint angles,
velocities and applied torques in, joint torque commands out, at the 1 kHz SYNC rate.
The ROS node (:mod:`delta_can.bridge_node`) is a thin shell around it; every setting is
a field of :class:`delta_can.config.BridgeConfig` (defaults in config/can_bridge.yaml).

Start-up (:meth:`DriveBridge.connect`, :meth:`DriveBridge.configure`):

1. python-can bus; one ``canopen.profiles.p402.BaseNode402`` per node ID, object
   dictionary from the EDS.
2. Per drive, NMT PRE-OPERATIONAL, then by SDO: identity 0x1018 (vendor / product against
   ``vendor_id`` / ``product_code``), the drive settings against robot.yaml (0x6076 rated
   torque, 0x608F encoder resolution, 0x6091 gear ratio; ``verify_drive_settings``), 0x6502
   must support cyclic synchronous torque; 0x6060 = 10 (read back in 0x6061), 0x6071 = 0,
   0x6072 = the peak clamp, 0x1006 = ``sync_period``, 0x1017 drive heartbeat, the
   fail-safes 0x1016 (consumer of the bridge's heartbeat, ``consumer_heartbeat_time``) and
   0x6007 (``abort_connection_option``, quick stop), and the PDO mapping
   (:data:`delta_can.cia.RPDO_LAYOUT`, :data:`delta_can.cia.TPDO_LAYOUTS`). The per mille
   of 0x6071 / 0x6077 are of the drive's own 0x6076 (an integer, mN*m): the bridge scales
   with the value it reads, not with robot.yaml's. Then NMT OPERATIONAL.

The cycle (:meth:`DriveBridge.step`, once per SYNC):

1. safety checks on what arrived since the last SYNC (below);
2. the CiA 402 state machine, non-blocking: one controlword per drive per cycle towards
   OPERATION ENABLED, or the stop;
3. RPDO1 of every drive (controlword + target torque), then, with ``sync_source:
   bridge_thread``, SYNC; the bridge's heartbeat every ``heartbeat_period``. The drives
   answer with their TPDOs sampled at the SYNC; when all have arrived the bridge emits a
   :class:`JointFeedback` stamped ``k * sync_period`` (k the SYNC slot since the start,
   late slots skipped: plant time on the wall clock, delta_common.timebase).

Who runs the cycle (``sync_source``):

* ``bridge_thread``: :meth:`start_realtime`'s thread sleeps to each slot and calls
  :meth:`step`, which sends the SYNC itself after the RPDOs;
* ``kernel``: ``bus.send_periodic`` sends SYNC (socketcan: the kernel's broadcast manager,
  kernel timers, no Python in the loop; other interfaces: python-can's timer thread); the
  bridge reacts to each SYNC it receives (the kernel's echo on socketcan, its own echo on
  virtual and udp_multicast) and runs :meth:`step` from the receive thread: event-driven;
* ``drive``: the drive ``sync_producer_node`` produces SYNC (0x1005 bit 30 and 0x1006,
  written at :meth:`start_realtime`); the bridge reacts to it as with ``kernel``.

With an external SYNC the RPDOs of a cycle follow its SYNC, so with a synchronous RPDO
(transmission type 1) a command latches at the next SYNC: one cycle of delay (documented
in docs/can_bridge.md); with 255 it acts on arrival in every mode.

Safety: commands are clamped to ``max_torque_permille`` (0x6072) and the I2t limit
(:mod:`delta_can.limits`); non-finite commands are rejected and counted. A trip latches
until :meth:`reset`. Trips: a statusword fault bit, an EMCY, a drive leaving OPERATION
ENABLED, TPDOs missing for ``tpdo_timeout`` or no command for ``command_watchdog`` (both
counted in SYNC cycles), no cycle for ``stall_timeout`` on the wall clock (``stall``: a
stalled host, a lost SYNC; a supervisor thread catches a cycle that never comes), a joint
beyond robot.yaml's limits + ``joint_limit_margin`` or faster than ``velocity_limit``,
bus-off (error frames, ``bus.state``; the TX queue is flushed), a drive's boot-up message
(``drive_reboot``: it lost its configuration; :meth:`reset` configures it again), the
drives not enabled within ``enable_timeout``, CAN sends failing. The reaction
(``stop_reaction``): quick stop (controlword 0x0002, the drive's 0x605A reaction; the arms
of a Delta then fall) confirmed by the statuswords, or ``hold`` for the trips that leave
drives and feedback sound (``command_watchdog``, ``stall``): the bridge keeps the pose of
the trip with its own PD. :meth:`close` (SIGINT/SIGTERM) quick-stops every drive, waits for
the statuswords, reads each back by SDO (QUICK STOP ACTIVE or SWITCH ON DISABLED, else
quick stop by SDO and read again), logs the outcome (:attr:`DriveBridge.stop_outcome`),
then NMT PRE-OPERATIONAL. Commands and the stop share one lock with the RPDO send, so no
command can follow a stop's quick stop.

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
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
from canopen.profiles.p402 import BaseNode402, OperationMode, State402
from numpy.typing import ArrayLike, NDArray

from delta_can.cia import (
    FAULT,
    HEARTBEAT_COB_BASE,
    NMT_STATE_BOOTUP,
    NMT_STATE_OPERATIONAL,
    OD_ABORT_CONNECTION,
    OD_CONSUMER_HEARTBEAT,
    OD_CONTROLWORD,
    OD_CYCLE_PERIOD,
    OD_ENCODER_RESOLUTION,
    OD_ERROR_CODE,
    OD_GEAR_RATIO,
    OD_IDENTITY,
    OD_MAX_TORQUE,
    OD_MODE,
    OD_MODE_DISPLAY,
    OD_POSITION_ACTUAL,
    OD_PRODUCER_HEARTBEAT,
    OD_RATED_TORQUE,
    OD_STATUSWORD,
    OD_SUPPORTED_MODES,
    OD_SYNC_COB_ID,
    OD_TARGET_TORQUE,
    OD_TORQUE_ACTUAL,
    OD_VELOCITY_ACTUAL,
    OPERATION_ENABLED,
    RPDO_LAYOUT,
    STATUSWORD_FAULT_BIT,
    STOPPED_STATES,
    SYNC_COB_ID,
    SYNC_EVERY_CYCLE,
    SYNC_GENERATE_BIT,
    TPDO_LAYOUTS,
    PdoLayout,
    bus_load,
    cia402_state,
    controlword_towards_enabled,
    error_code_text,
    error_frame_classes,
    error_frame_passive,
    pdo_struct,
)
from delta_can.config import BridgeConfig, units_from_config
from delta_can.limits import I2tLimiter, PoseHold, SoftStartRamp
from delta_can.units import DriveUnits, UnitConversionError
from delta_common.config import ConfigError, load_scenarios
from delta_common.robot_config import RobotConfig, as_robot_config, load_robot_config
from delta_common.timebase import step_stamp_ns

logger = logging.getLogger("delta_can.bridge")

FloatArray = NDArray[np.float64]

#: GIL switch interval the realtime mode sets for the process (s); CPython's default is 5 ms.
GIL_SWITCH_INTERVAL_S = 0.0002
#: Consecutive cycles with a failed CAN send before the bridge trips.
MAX_CONSECUTIVE_SEND_ERRORS = 3
#: Trips after which ``stop_reaction: hold`` may hold the pose (drives and feedback sound).
HOLDABLE_TRIPS = ("command_watchdog", "stall")
#: The soft start may settle this long after its ramp (plus enable_timeout) before it trips.
SOFT_START_SETTLE_S = 2.0
#: How often the supervisor thread looks at the cycle (s, at most).
SUPERVISOR_PERIOD_S = 0.005
#: How often the supervisor reads ``bus.state`` (s).
BUS_STATE_POLL_S = 0.1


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
    SOFT_START = "soft_start"
    RUNNING = "running"
    TRIPPED = "tripped"
    STOPPING = "stopping"
    CLOSED = "closed"


#: States in which the bridge cycles and the drives are (being) enabled.
ACTIVE_STATES = (BridgeState.ENABLING, BridgeState.SOFT_START, BridgeState.RUNNING)
#: States in which :meth:`DriveBridge.step` may run.
CYCLING_STATES = (BridgeState.CONFIGURED, *ACTIVE_STATES, BridgeState.TRIPPED,
                  BridgeState.STOPPING)


def default_eds_path() -> Path:
    """The EDS shipped with the package (``config/can/delta_drive.eds``)."""
    from delta_common.config import config_dir

    return config_dir() / "can" / "delta_drive.eds"


@dataclass(frozen=True)
class TripReason:
    """Why the bridge stopped the drives."""

    kind: str  # drive_fault | emcy | drive_state | tpdo_timeout | command_watchdog | stall
    #            | joint_limit | velocity_limit | bus_off | drive_reboot | enable_timeout
    #            | soft_start | bus_error
    message: str
    node_id: int | None
    cycle: int
    time_ns: int


@dataclass(frozen=True)
class StopOutcome:
    """What a stop (trip or close) found when it read the statuswords back."""

    confirmed: bool
    how: str  # "TPDO" (statuswords of the cycle) or "SDO" (read back after the cycle)
    states: dict[int, str]  # node ID -> CiA 402 state (or why unknown)
    text: str


@dataclass(frozen=True)
class JointFeedback:
    """One sample of the three joints, taken by the drives at one SYNC."""

    cycle: int
    stamp_ns: int  # the stamp clock at that SYNC (ROS time in the node)
    position: FloatArray  # rad
    velocity: FloatArray  # rad/s
    effort: FloatArray  # N*m, drive torque at the joint before the gear's losses (torque
    #                     actual 0x6077 x ratio: the simulator's effort, the TDE's tau)
    statuswords: tuple[int, ...]
    #: The node publishes it: not during a soft start (nor before the first one ended), not
    #: during the bring-up. Tripped and stopping samples are published (the simulator, too,
    #: goes on publishing its states in its safe state).
    publish: bool = True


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
    configured: bool = True
    error_code: int = 0
    error_text: str = ""
    identity: str = ""
    i2t_fraction: float = 0.0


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
    sync_source: str = "bridge_thread"
    holding: bool = False
    stop_outcome: StopOutcome | None = None
    error_frames: int = 0
    error_passive: int = 0
    bus_off_events: int = 0
    tx_flushes: int = 0
    i2t_limited: int = 0
    longest_cycle_gap_ms: float = 0.0
    pacing_timeouts: int = 0


def _no_response(exc: BaseException) -> bool:
    return isinstance(exc, canopen.SdoCommunicationError) and not isinstance(
        exc, canopen.SdoAbortedError
    )


class _DriveLink:
    """Bridge-side state of one drive (written by the notifier thread and the cycle)."""

    def __init__(self, joint: int, node: BaseNode402) -> None:
        self.joint = joint
        self.node = node
        self.node_id = node.id
        self.statusword = 0
        self.statusword_cycle = -1  # cycle of the TPDO that carried the last statusword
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
        self.configured = False
        self.booted = False  # a boot-up message came after configuration
        self.error_code = 0  # 0x603F, read on a fault
        self.error_code_pending = False
        self.identity = ""
        self.rated_torque_mnm: int | None = None  # 0x6076

    @property
    def state(self) -> str:
        return cia402_state(self.statusword)


class DriveBridge:
    """Three CiA 402 drives behind one joint-space interface (see the module docstring).

    Typical use::

        bridge = DriveBridge(BridgeConfig.load(interface="socketcan", channel="can0"))
        bridge.connect(); bridge.configure()
        bridge.add_feedback_callback(on_sample)   # called in the CAN receive thread
        bridge.start_realtime()                   # the SYNC source runs the cycle
        bridge.wait_for_state(BridgeState.RUNNING, timeout=5.0)
        bridge.set_command([0.1, 0.0, -0.1])      # joint N*m, answer to each sample
        ...
        bridge.close()                            # quick stop, read back, pre-operational
    """

    def __init__(self, config: BridgeConfig, robot: RobotConfig | Mapping[str, Any] | None = None,
                 *,
                 units: DriveUnits | None = None, bus: can.BusABC | None = None) -> None:
        self.config = config
        self.robot = as_robot_config(robot) if robot is not None else load_robot_config(
            config.robot_config or None)
        #: Units given by the caller are kept; else built from robot.yaml and rescaled to
        #: the drives' 0x6076 at configure().
        self._units_given = units is not None
        self.units = units if units is not None else units_from_config(self.robot, config)
        self._given_bus = bus
        self.network: canopen.Network | None = None
        self.links: list[_DriveLink] = []
        self.state = BridgeState.DISCONNECTED
        self._lock = threading.RLock()
        # RPDO data + send, and the decision what to send, from the cycle and commands.
        # Order: _tx_lock before _lock, never the other way round.
        self._tx_lock = threading.RLock()
        self._sdo_lock = threading.Lock()  # one SDO transfer at a time after start
        self._state_changed = threading.Condition(self._lock)
        self._feedback_ready = threading.Condition(self._lock)
        self._answered = threading.Condition(self._lock)  # sync_pacing: command
        self._answered_stamp = -1
        self._feedback_callbacks: list[Callable[[JointFeedback], None]] = []
        self._trip_callbacks: list[Callable[[TripReason], None]] = []
        self._stop_callbacks: list[Callable[[StopOutcome], None]] = []
        # cycle bookkeeping
        self._cycle = 0
        # (cycle, wall time.time() of its SYNC, stamp) of the last SYNCs: a TPDO belongs to
        # the last SYNC before its CAN timestamp, however late the receive thread gets to it.
        self._sync_log: collections.deque[tuple[int, float, int]] = collections.deque(maxlen=64)
        self._feedback_cycle = -1
        self._latest_feedback: JointFeedback | None = None
        self._enabling_since_ns = 0
        self._enabling_cycle = 0
        self._reset_requested = False
        self._last_cycle_ns = 0  # monotonic time of the last cycle (0: none yet)
        self._longest_gap_ns = 0
        self._last_heartbeat_ns = -(10**18)
        # command
        self._command = np.zeros(3, dtype=np.int64)
        self._armed = False
        self._last_command_cycle = 0
        self._sent_permille = np.zeros(3, dtype=np.int64)
        # limits and the bridge's own position loop
        period_s = config.sync_period
        self.i2t = I2tLimiter(config.i2t_limit_permille, config.i2t_time_constant, period_s)
        self._pd = PoseHold(config.hold_stiffness, config.hold_damping, config.hold_integral,
                            period_s, self.units.max_joint_torque)
        self._ramp: SoftStartRamp | None = None
        self._ramp_start_ns = 0  # stamp of the soft start's first cycle
        self._stamp_ns = 0  # stamp of the cycle being planned (plant time, wall-clock slots)
        self._hold_pose: FloatArray | None = None  # pose the PD holds (trip hold / idle)
        self._holding = False  # tripped and holding (stop_reaction hold)
        self._soft_start_goal: FloatArray | None = None
        self._ran = False  # RUNNING was reached once (samples are published from then on)
        limits = self.robot.joint_limits
        self.joint_lower = limits.lower
        self.joint_upper = limits.upper
        self.velocity_limit = config.velocity_limit if config.velocity_limit > 0 \
            else limits.max_velocity
        # bring-up
        self._enable_mask = [True, True, True]
        self._manual_torque: FloatArray | None = None
        # safety
        self.trip: TripReason | None = None
        self.last_trip: TripReason | None = None
        self._stop_since_cycle: int | None = None  # cycle of the quick stop being confirmed
        self._stop_deadline_ns = 0
        self.stop_outcome: StopOutcome | None = None
        self._bus_off_pending: str | None = None
        # counters
        self.counters: collections.Counter[str] = collections.Counter()
        self._send_error_streak = 0
        self._sync_sent_ns: collections.deque[int] = collections.deque(maxlen=5000)
        # SYNC sent -> last TPDO of that cycle received, seconds (CAN timestamps)
        self._feedback_latency_s: collections.deque[float] = collections.deque(maxlen=5000)
        # realtime
        self._thread: threading.Thread | None = None
        self._supervisor: threading.Thread | None = None
        self._stop = threading.Event()
        self._stamp_origin_ns = 0
        self._sync_task: Any = None
        self._first_sync_wall: float | None = None
        self._last_slot = -1
        self._external_sync_active = False
        self._flush_unsupported_logged = False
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
            node.sdo.RESPONSE_TIMEOUT = float(self.config.sdo_timeout)
            network.add_node(node)
            self.links.append(_DriveLink(joint, node))
        kwargs: dict[str, Any] = dict(self.config.bus_kwargs)
        if self._given_bus is None:
            kwargs.update(interface=self.config.interface, channel=self.config.channel)
            if self.config.bitrate:
                kwargs["bitrate"] = int(self.config.bitrate)
            if self.config.interface == "virtual" and self.config.sync_source == "kernel":
                # python-can's virtual bus does not echo a bus's own frames: the bridge
                # must see the SYNCs its periodic task sends (socketcan echoes them). (No
                # rx_queue_size: a full virtual queue blocks the sender, unlike a CAN bus.)
                kwargs.setdefault("receive_own_messages", True)
        try:
            network.connect(**kwargs)
        except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
            raise BridgeError(
                f"cannot open CAN bus {self.config.interface}:{self.config.channel}: {exc}"
            ) from None
        self.network = network
        for link in self.links:
            link.node.emcy.add_callback(lambda err, link=link: self._on_emcy(link, err))
            link.node.nmt.add_heartbeat_callback(
                lambda state, link=link: self._on_nmt_state(link, state))
        assert network.notifier is not None
        network.notifier.add_listener(_ErrorFrameListener(self))
        if self.config.sync_source != "bridge_thread":
            network.subscribe(SYNC_COB_ID, self._on_sync_frame)
        self._set_state(BridgeState.CONNECTED)
        logger.info("CAN bus %s:%s open, drives %s, SYNC from %s", self.config.interface,
                    self.config.channel, list(self.config.node_ids), self.config.sync_source)

    def configure(self) -> None:
        """Identity, drive checks, scaling, mode 10, limits, fail-safes, PDO mapping; NMT start."""
        if self.state is not BridgeState.CONNECTED:
            raise BridgeStateError(f"configure() in state {self.state.value}")
        for link in self.links:
            link.node.nmt.state = "PRE-OPERATIONAL"
        for link in self.links:
            self._check_identity(link)
            self._check_settings(link)
        self._scale_from_drives()
        for link in self.links:
            self._configure_drive(link)
        for link in self.links:
            link.node.nmt.state = "OPERATIONAL"
            link.configured = True
            link.booted = False
        self._set_state(BridgeState.CONFIGURED)
        logger.info("drives configured: cyclic synchronous torque, PDOs mapped, heartbeat "
                    "consumer %g s -> 0x6007 = %d, NMT started",
                    self.config.consumer_heartbeat_time, self.config.abort_connection_option)
        load = self.estimated_bus_load()
        if not self.config.software_bus and load > 0.8:
            logger.warning("estimated CAN bus load %.0f %% at %d bit/s (pdo_layout %s)",
                           100 * load, self.config.bitrate, self.config.pdo_layout)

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

    def _check_identity(self, link: _DriveLink) -> None:
        """0x1018 vendor ID / product code against ``vendor_id`` / ``product_code``."""
        vendor = self._sdo_read(link, OD_IDENTITY, "vendor ID", 1)
        product = self._sdo_read(link, OD_IDENTITY, "product code", 2)
        extra = []
        for sub, name in ((3, "revision"), (4, "serial")):
            with contextlib.suppress(DriveSetupError):
                extra.append(f"{name} 0x{self._sdo_read(link, OD_IDENTITY, name, sub):08X}")
        link.identity = ", ".join([f"vendor 0x{vendor:08X}", f"product 0x{product:08X}",
                                   *extra])
        logger.info("node %d: identity %s", link.node_id, link.identity)
        for name, expected, actual in (("vendor ID", self.config.vendor_id, vendor),
                                       ("product code", self.config.product_code, product)):
            if expected >= 0 and actual != expected:
                raise DriveSetupError(f"node {link.node_id}: 0x1018 {name} is 0x{actual:08X}, "
                                      f"expected 0x{expected:08X} (wrong drive or node ID?)")

    def _check_settings(self, link: _DriveLink) -> None:
        """Rated torque / encoder / gear objects against robot.yaml (``verify_drive_settings``)."""
        problems: list[str] = []
        link.rated_torque_mnm = None
        try:
            link.rated_torque_mnm = self._sdo_read(link, OD_RATED_TORQUE, "rated torque")
        except DriveNotRespondingError:
            raise
        except DriveSetupError as exc:
            logger.warning("node %d: 0x6076 not readable (%s): scaling from robot.yaml",
                           link.node_id, exc)
        if self.config.verify_drive_settings == "off":
            return
        rated_yaml = self.robot.motor.rated_torque * 1000.0
        checks: list[tuple[str, Callable[[], float], float, float]] = [
            ("encoder counts per motor turn 0x608F",
             lambda: self._sdo_read(link, OD_ENCODER_RESOLUTION, "encoder", 1)
             / max(1, self._sdo_read(link, OD_ENCODER_RESOLUTION, "encoder", 2)),
             float(self.units.counts_per_rev), 1e-9),
            ("gear ratio 0x6091",
             lambda: self._sdo_read(link, OD_GEAR_RATIO, "gear ratio", 1)
             / max(1, self._sdo_read(link, OD_GEAR_RATIO, "gear ratio", 2)),
             float(self.units.gear_ratio), 1e-6),
        ]
        if link.rated_torque_mnm is not None:
            rated = float(link.rated_torque_mnm)
            checks.insert(0, ("rated torque 0x6076 [mN*m]", lambda: rated, rated_yaml, 0.6))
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
        level = logging.ERROR if self.config.verify_drive_settings == "error" else logging.WARNING
        for text in problems:
            logger.log(level, "%s", text)
        if problems and self.config.verify_drive_settings == "error":
            raise DriveSetupError("; ".join(problems))

    def _scale_from_drives(self) -> None:
        """Units from the drives' 0x6076 (every drive the same), unless given by the caller."""
        if self._units_given:
            return
        values = {link.rated_torque_mnm for link in self.links}
        if None in values:
            return  # logged by _check_settings: robot.yaml's value stays
        if len(values) != 1:
            raise DriveSetupError(f"the drives report different rated torques 0x6076 "
                                  f"{sorted(v for v in values if v is not None)} mN*m")
        rated = float(values.pop()) / 1000.0  # type: ignore[arg-type]
        self.units = units_from_config(self.robot, self.config, rated_torque=rated)
        self._pd.torque_limit = self.units.max_joint_torque
        logger.info("torque scale from the drives: 0x6076 = %g mN*m, clamp %d per mille "
                    "(%.3f N*m at the joint)", rated * 1000, self.units.max_torque_permille,
                    self.units.max_joint_torque)

    def _configure_drive(self, link: _DriveLink) -> None:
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
        with contextlib.suppress(DriveSetupError):  # a drive that produces SYNC stops
            self._sdo_write(link, OD_SYNC_COB_ID, SYNC_COB_ID, "COB-ID SYNC")
        if self.config.drive_heartbeat_period > 0:
            self._sdo_write(link, OD_PRODUCER_HEARTBEAT,
                            round(self.config.drive_heartbeat_period * 1000), "heartbeat time")
        self._configure_fail_safes(link)
        self._map_pdos(link)

    def _configure_fail_safes(self, link: _DriveLink) -> None:
        """0x1016 consumer heartbeat (the bridge's) and 0x6007 abort connection option."""
        consumer_ms = round(self.config.consumer_heartbeat_time * 1000)
        if consumer_ms <= 0:
            return
        self._sdo_write(link, OD_ABORT_CONNECTION, self.config.abort_connection_option,
                        "abort connection option code")
        entry = (self.config.master_node_id << 16) | consumer_ms
        self._sdo_write(link, OD_CONSUMER_HEARTBEAT, entry, "consumer heartbeat time", 1)
        readback = self._sdo_read(link, OD_CONSUMER_HEARTBEAT, "consumer heartbeat time", 1)
        if readback != entry:
            raise DriveSetupError(f"node {link.node_id}: 0x1016:1 reads 0x{readback:08X}, "
                                  f"written 0x{entry:08X}")

    def _map_pdos(self, link: _DriveLink) -> None:
        """Write the PDO mapping of RPDO_LAYOUT / the TPDO layout by SDO (PdoMap.save)."""
        node = link.node
        tpdo_layout = TPDO_LAYOUTS[self.config.pdo_layout]
        try:
            node.rpdo.read()
            node.tpdo.read()
            rpdo_type = self.config.rpdo_transmission_type
            for maps, layout, trans in ((node.rpdo, RPDO_LAYOUT, rpdo_type),
                                        (node.tpdo, tpdo_layout, SYNC_EVERY_CYCLE)):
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
        structs = {}
        for number, _, _ in tpdo_layout:
            tpdo_layout_struct = pdo_struct(node.tpdo.map[number])
            if tpdo_layout_struct is not None:
                structs[node.tpdo.map[number].cob_id] = tpdo_layout_struct
        link.tpdo_structs = structs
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
        link.tpdo_cycle = {node.tpdo.map[n].cob_id: -1 for n, _, _ in tpdo_layout}
        link.velocity_from_positions = not any(
            index == OD_VELOCITY_ACTUAL for _, _, e in tpdo_layout for index, _ in e
        )

    def estimated_bus_load(self) -> float:
        """Worst-case fraction of the bus the cyclic traffic takes (:func:`bus_load`)."""
        return bus_load(TPDO_LAYOUTS[self.config.pdo_layout], len(self.config.node_ids),
                        self.config.sync_period, self.config.bitrate or 1_000_000,
                        self.config.heartbeat_period)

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

    def add_stop_callback(self, callback: Callable[[StopOutcome], None]) -> None:
        """``callback(outcome)`` when a trip's stop is confirmed or found not confirmed."""
        self._stop_callbacks.append(callback)

    def _on_tpdo(self, link: _DriveLink, pdo_map: canopen.pdo.PdoMap) -> None:
        layout = link.tpdo_structs.get(pdo_map.cob_id)
        if layout is not None and len(pdo_map.data) == layout[1].size:
            values = dict(zip(layout[0], layout[1].unpack(pdo_map.data), strict=True))
        else:
            values = {var.index: var.raw for var in pdo_map if var.length}
        feedback: JointFeedback | None = None
        read_error_code = False
        with self._lock:
            cycle, stamp = self._cycle_of(pdo_map.timestamp)
            if OD_STATUSWORD in values:
                link.statusword = int(values[OD_STATUSWORD])
                link.statusword_cycle = cycle
                if link.statusword & STATUSWORD_FAULT_BIT:
                    read_error_code = not link.error_code_pending and not link.error_code
                    link.error_code_pending = link.error_code_pending or read_error_code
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
        if read_error_code:
            self._in_background(lambda: self._read_error_code(link))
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
        dt = (cycle - previous[0]) * self.config.sync_period
        counts_per_s = (counts - previous[1]) / dt
        return round(counts_per_s * self.units.velocity_units_per_count_s)

    def _cycle_of(self, timestamp: float | None) -> tuple[int, int]:
        """(cycle, stamp) of the last SYNC before a CAN message timestamp.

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
        """Stamp of the last SYNC (0 before the first)."""
        return self._sync_log[-1][2] if self._sync_log else 0

    def _sync_sent_wall(self, cycle: int) -> float | None:
        for logged, sent, _ in reversed(self._sync_log):
            if logged == cycle:
                return sent
        return None

    def _measured(self) -> tuple[FloatArray, FloatArray]:
        """(q, qd) in joint units from the latest TPDO values of every drive."""
        counts = [link.position_counts for link in self.links]
        velocity = [link.velocity_units for link in self.links]
        return self.units.counts_to_joint(counts), self.units.velocity_to_joint(velocity)

    def _make_feedback(self, cycle: int, stamp_ns: int) -> JointFeedback:
        q, qd = self._measured()
        torque = [link.torque_actual for link in self.links]
        return JointFeedback(
            cycle=cycle,
            stamp_ns=stamp_ns,
            position=q,
            velocity=qd,
            effort=self.units.permille_to_drive_torque(torque),
            statuswords=tuple(link.statusword for link in self.links),
            publish=self._publishable(),
        )

    def _publishable(self) -> bool:
        """From the first RUNNING sample on (the first state the controller's commands act
        on), except during a soft start and the bring-up."""
        state = self.state
        if state is BridgeState.RUNNING:
            self._ran = True
        if self._manual_torque is not None or self.config.bringup or \
                state is BridgeState.SOFT_START:
            return False
        return self._ran

    def _on_emcy(self, link: _DriveLink, error: canopen.emcy.EmcyError) -> None:
        with self._lock:
            link.emcy_count += 1
            link.last_emcy = f"0x{error.code:04X} {error_code_text(error.code)}"
            if error.code & 0xFF00:
                link.emcy_pending.append(error)
        logger.warning("node %d: EMCY %s (register 0x%02X)", link.node_id, link.last_emcy,
                       error.register)

    def _on_nmt_state(self, link: _DriveLink, state: int) -> None:
        """Heartbeat / boot-up of a drive (notifier thread)."""
        if state != NMT_STATE_BOOTUP:
            return
        with self._lock:
            if not link.configured:
                return  # booting before or during our configuration: nothing was lost
            link.configured = False
            link.booted = True
        logger.warning("node %d: boot-up message: the drive restarted and lost its "
                       "configuration", link.node_id)

    def _on_error_frame(self, msg: can.Message) -> None:
        """A CAN error frame (notifier thread): counted; bus-off trips (next cycle)."""
        classes = error_frame_classes(msg.arbitration_id)
        with self._lock:
            self.counters["error_frames"] += 1
            if error_frame_passive(msg.arbitration_id, msg.data):
                self.counters["error_passive"] += 1
            if "bus off" in classes:
                self.counters["bus_off_events"] += 1
                self._bus_off_pending = "error frame: " + ", ".join(classes)
        if "bus off" in classes or "controller restarted" in classes:
            logger.error("CAN error frame: %s", ", ".join(classes) or "unclassified")

    def _poll_bus_state(self) -> None:
        network = self.network
        bus = network.bus if network is not None else None
        if bus is None:
            return
        try:
            state = bus.state
        except (NotImplementedError, can.CanError, OSError, AttributeError):
            return
        if state is can.BusState.ERROR:
            with self._lock:
                if self._bus_off_pending is None and self.state in ACTIVE_STATES:
                    self.counters["bus_off_events"] += 1
                    self._bus_off_pending = "bus state ERROR (bus off)"

    def _flush_tx(self) -> None:
        """Drop the frames still queued for sending (old RPDOs must not replay)."""
        network = self.network
        if network is None or network.bus is None:
            return
        try:
            network.bus.flush_tx_buffer()
            self.counters["tx_flushes"] += 1
            logger.warning("CAN TX queue flushed")
        except NotImplementedError:
            if not self._flush_unsupported_logged:
                self._flush_unsupported_logged = True
                logger.warning("interface %s cannot flush its TX queue: frames queued "
                               "before the bus-off may be sent on recovery (socketcan: keep "
                               "txqueuelen small, docs/can_bridge.md)", self.config.interface)
        except (can.CanError, OSError) as exc:
            logger.warning("CAN TX flush failed: %s", exc)

    # ------------------------------------------------------------------ background SDO
    def _in_background(self, job: Callable[[], None]) -> None:
        """Run an SDO job outside the cycle (one SDO transfer at a time)."""

        def run() -> None:
            try:
                with self._sdo_lock:
                    job()
            except Exception:
                logger.exception("background SDO job failed")

        threading.Thread(target=run, name="delta_can_sdo", daemon=True).start()

    def _read_error_code(self, link: _DriveLink) -> None:
        """0x603F of a faulted drive, into the log and /diagnostics."""
        try:
            code = self._sdo_read(link, OD_ERROR_CODE, "error code")
        except DriveSetupError as exc:
            logger.warning("node %d: 0x603F not readable: %s", link.node_id, exc)
            code = 0
        with self._lock:
            link.error_code = code
            link.error_code_pending = False
        if code:
            logger.error("node %d: error code 0x603F = 0x%04X (%s)", link.node_id, code,
                         error_code_text(code))

    # ------------------------------------------------------------------ commands
    def set_command(self, effort: ArrayLike, stamp_ns: int | None = None) -> bool:
        """Joint torques (N*m) for the next SYNC; False if rejected (non-finite or not running).

        Raises :class:`CommandError` for anything but three numbers. The state check and
        the RPDO send happen under the send lock, so a command can never follow the quick
        stop of a trip that happened meanwhile.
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
        with self._tx_lock:
            with self._lock:
                if self.state is not BridgeState.RUNNING or self._manual_torque is not None:
                    self.counters["commands_ignored"] += 1
                    return False
                permille, limited = self.i2t.clamp(permille)
                self.last_command_latency_ns = self._latency_of(stamp_ns)
                if stamp_ns is not None and stamp_ns > self._answered_stamp:
                    self._answered_stamp = stamp_ns
                    self._answered.notify_all()
                self._command = permille
                self._armed = True
                self._last_command_cycle = self._cycle
                self.counters["commands_accepted"] += 1
                if clamped.any():
                    self.counters["commands_clamped"] += 1
                if limited.any():
                    self.counters["i2t_limited"] += 1
                outputs = [(link, State402.CW_OPERATION_ENABLED, int(permille[j]))
                           for j, link in enumerate(self.links)]
                send_now = self._commands_on_arrival
            if send_now:
                self._send_rpdos(outputs)
        return True

    @property
    def _commands_on_arrival(self) -> bool:
        """Commands go out at once: asynchronous RPDOs, or an external SYNC source (the
        cycle then runs right after a SYNC, too early for the answer to its sample)."""
        return self.config.rpdo_asynchronous or self.config.sync_source != "bridge_thread"

    def request_reset(self) -> bool:
        """Ask for a reset of a trip (done by the next cycle); False if not tripped.

        Drives that rebooted are not configured again here: :meth:`reset` does that.
        """
        with self._lock:
            if self.state is not BridgeState.TRIPPED:
                return False
            self._reset_requested = True
            return True

    def reset(self) -> tuple[bool, str]:
        """Reset a trip: reconfigure rebooted drives (SDO), flush after bus-off, re-enable.

        Blocking (SDO); call it outside the cycle (the node's ``~/reset`` service). Returns
        (accepted, message); the bridge is RUNNING again once the drives are enabled.
        """
        with self._lock:
            if self.state is not BridgeState.TRIPPED:
                return False, f"not tripped (bridge {self.state.value})"
            unconfigured = [link for link in self.links if not link.configured]
            bus_off = self.trip is not None and self.trip.kind == "bus_off"
        done = []
        for link in unconfigured:
            with self._sdo_lock:
                try:
                    link.node.nmt.state = "PRE-OPERATIONAL"
                    self._check_identity(link)
                    self._check_settings(link)
                    if not self._units_given and link.rated_torque_mnm is not None and \
                            abs(link.rated_torque_mnm - self.units.rated_torque * 1000) > 0.5:
                        raise DriveSetupError(
                            f"node {link.node_id}: 0x6076 is now {link.rated_torque_mnm} "
                            f"mN*m, the others {self.units.rated_torque * 1000:g}")
                    self._configure_drive(link)
                    link.node.nmt.state = "OPERATIONAL"
                except DriveSetupError as exc:
                    logger.error("reset: node %d not reconfigured: %s", link.node_id, exc)
                    return False, f"node {link.node_id} not reconfigured: {exc}"
            with self._lock:
                link.configured = True
                link.booted = False
                link.error_code = 0
            done.append(link.node_id)
            logger.info("reset: node %d reconfigured (PDO mapping, mode, limits, heartbeat)",
                        link.node_id)
        if bus_off:
            self._flush_tx()
        self.request_reset()
        return True, ("reconfigured node(s) " + ", ".join(map(str, done)) + "; "
                      if done else "") + "re-enabling"

    # ------------------------------------------------------------------ bring-up hooks
    def set_enable_mask(self, mask: list[bool]) -> None:
        """Bring-up: which drives the state machine enables (the others: disable voltage)."""
        with self._lock:
            self._enable_mask = [bool(m) for m in mask]
            if self.state in (BridgeState.RUNNING, BridgeState.SOFT_START):
                self._begin_enabling(self._last_cycle_ns)

    def set_manual_torque(self, tau: ArrayLike | None) -> None:
        """Bring-up: joint torques the cycle applies instead of commands (None: off)."""
        with self._lock:
            self._manual_torque = None if tau is None else np.asarray(tau, dtype=float).copy()

    # ------------------------------------------------------------------ cycle
    def step(self, now_ns: int | None = None, stamp_ns: int | None = None, *,
             sync_wall: float | None = None) -> None:
        """One cycle: safety checks, state machine, RPDOs, SYNC (module docstring).

        ``sync_wall`` (``time.time()`` of a SYNC received from elsewhere): the cycle of an
        external SYNC (``sync_source`` kernel or drive); the bridge sends no SYNC itself.
        """
        if self.state not in CYCLING_STATES:
            raise BridgeStateError(f"step() in state {self.state.value}")
        if now_ns is None:
            now_ns = time.monotonic_ns()
        stamp = now_ns if stamp_ns is None else stamp_ns
        trips: list[TripReason] = []
        outcome: StopOutcome | None = None
        with self._tx_lock:
            with self._lock:
                self._stamp_ns = stamp
                if self.state is BridgeState.CONFIGURED:
                    self._begin_enabling(now_ns)
                if self._reset_requested:
                    self._reset_requested = False
                    self._begin_enabling(now_ns)
                    logger.info("reset: re-enabling the drives")
                trip = self._check_stall(now_ns, sync_wall)
                if trip is None:
                    trip = self._check_safety(now_ns)
                if trip is not None:
                    trips.append(trip)
                outputs = self._plan_outputs()
                self._advance_state(now_ns, trips)
                outcome = self._check_stop_confirmation(now_ns)
                heartbeat = self.config.heartbeat_period > 0 and (
                    now_ns - self._last_heartbeat_ns >= self.config.heartbeat_period * 1e9
                    - self.config.sync_period_ns / 2)
                if heartbeat:
                    self._last_heartbeat_ns = now_ns
                self.i2t.update(self._sent_permille)
            if trips and trips[0].kind == "bus_off":
                self._flush_tx()
            self._transmit(outputs, now_ns, stamp, sync_wall, heartbeat)
        for reason in trips:
            for callback in self._trip_callbacks:
                try:
                    callback(reason)
                except Exception:
                    logger.exception("trip callback failed")
        if outcome is not None:
            for stop_callback in self._stop_callbacks:
                try:
                    stop_callback(outcome)
                except Exception:
                    logger.exception("stop callback failed")

    def _begin_enabling(self, now_ns: int) -> None:
        self.trip = None
        self._holding = False
        self._armed = False
        self._ramp = None
        self._command = np.zeros(3, dtype=np.int64)
        self._enabling_since_ns = now_ns
        self._enabling_cycle = self._cycle
        self._stop_since_cycle = None
        for link in self.links:
            link.emcy_pending.clear()
            link.last_tpdo_cycle = self._cycle
            link.error_code = 0
            link.node.emcy.reset()
        self._set_state(BridgeState.ENABLING)

    def _trip(self, kind: str, message: str, node_id: int | None, now_ns: int) -> TripReason:
        reason = TripReason(kind, message, node_id, self._cycle, now_ns)
        self.trip = reason
        self.last_trip = reason
        self.counters["trips"] += 1
        if kind == "command_watchdog":
            self.counters["watchdog_trips"] += 1
        if kind == "stall":
            self.counters["stall_trips"] += 1
        was_running = self.state is BridgeState.RUNNING
        self._armed = False
        self._command = np.zeros(3, dtype=np.int64)
        self._manual_torque = None
        self._ramp = None
        hold = (self.config.stop_reaction == "hold" and kind in HOLDABLE_TRIPS and was_running
                and self._latest_feedback is not None)
        self._holding = hold
        if hold:
            assert self._latest_feedback is not None
            self._hold_pose = self._latest_feedback.position.copy()
            self._pd.reset()
            self._stop_since_cycle = None
            action = "hold the pose with the bridge's PD"
        else:
            self._stop_since_cycle = self._cycle
            self._stop_deadline_ns = now_ns + round(self.config.stop_confirm_timeout * 1e9)
            action = "quick stop on every drive"
        self._set_state(BridgeState.TRIPPED)
        logger.error("TRIP (%s): %s -> %s; reset needed", kind, message, action)
        return reason

    def _check_stall(self, now_ns: int, sync_wall: float | None) -> TripReason | None:
        """The wall-clock watchdog: no cycle for ``stall_timeout`` (or a stale SYNC)."""
        last, self._last_cycle_ns = self._last_cycle_ns, now_ns
        gap = now_ns - last if last else 0
        self._longest_gap_ns = max(self._longest_gap_ns, gap) if self.state in ACTIVE_STATES \
            else self._longest_gap_ns
        if self.state not in ACTIVE_STATES and not self._holding:
            return None
        limit = self.config.stall_timeout_ns
        if last and gap > limit:
            return self._trip("stall", f"no bridge cycle for {gap / 1e6:.1f} ms on the wall "
                              f"clock (stall_timeout {limit / 1e6:g} ms)", None, now_ns)
        if sync_wall is not None:
            age = (time.time() - sync_wall) * 1e9
            if age > limit:
                return self._trip("stall", f"SYNC handled {age / 1e6:.1f} ms after it came "
                                  f"(stall_timeout {limit / 1e6:g} ms)", None, now_ns)
        return None

    def _check_safety(self, now_ns: int) -> TripReason | None:
        if self.state not in ACTIVE_STATES and not self._holding:
            return None
        running = self.state is BridgeState.RUNNING or self._holding
        if self._bus_off_pending is not None:
            text, self._bus_off_pending = self._bus_off_pending, None
            return self._escalate("bus_off", f"CAN bus off ({text})", None, now_ns)
        for j, link in enumerate(self.links):
            if not self._enable_mask[j]:
                continue
            where = f"node {link.node_id} (joint {link.joint + 1})"
            if link.booted:
                return self._escalate("drive_reboot", f"{where} sent a boot-up message: it "
                                      "restarted unconfigured; ~/reset configures it again",
                                      link.node_id, now_ns)
            if link.emcy_pending:
                error = link.emcy_pending[0]
                return self._escalate("emcy", f"{where}: EMCY 0x{error.code:04X} "
                                      f"{error_code_text(error.code)}", link.node_id, now_ns)
            if running and link.statusword & STATUSWORD_FAULT_BIT:
                return self._escalate("drive_fault", f"{where}: fault bit in statusword "
                                      f"0x{link.statusword:04X}", link.node_id, now_ns)
            if running and link.state != OPERATION_ENABLED:
                return self._escalate("drive_state", f"{where} left OPERATION ENABLED: "
                                      f"{link.state}", link.node_id, now_ns)
            age = self._age_ns(link.last_tpdo_cycle)
            # While enabling, a drive that has not answered yet is enable_timeout's: its
            # first TPDOs after NMT start may take longer than a steady-state cycle.
            answered = self.state is not BridgeState.ENABLING or \
                link.last_tpdo_cycle > self._enabling_cycle
            if answered and age > self.config.tpdo_timeout_ns:
                return self._escalate("tpdo_timeout", f"{where}: no TPDO for {age / 1e6:.1f} "
                                      f"ms (timeout {self.config.tpdo_timeout_ns / 1e6:g} ms)",
                                      link.node_id, now_ns)
        feedback = self._latest_feedback
        if feedback is not None and self.state is not BridgeState.ENABLING:
            fast = np.flatnonzero(np.abs(feedback.velocity) > self.velocity_limit)
            if fast.size:
                j = int(fast[0])
                return self._escalate("velocity_limit", f"joint {j + 1} at "
                                      f"{feedback.velocity[j]:.2f} rad/s (limit "
                                      f"{self.velocity_limit:g})", self.links[j].node_id,
                                      now_ns)
            if running and not self.config.bringup:
                margin = self.config.joint_limit_margin
                out = np.flatnonzero((feedback.position < self.joint_lower - margin)
                                     | (feedback.position > self.joint_upper + margin))
                if out.size:
                    j = int(out[0])
                    return self._escalate("joint_limit", f"joint {j + 1} at "
                                          f"{feedback.position[j]:.3f} rad, outside "
                                          f"[{self.joint_lower:g}, {self.joint_upper:g}] + "
                                          f"{margin:g} rad", self.links[j].node_id, now_ns)
        if self.state is BridgeState.RUNNING and self._armed:
            age = self._age_ns(self._last_command_cycle)
            if age > self.config.command_watchdog_ns:
                return self._trip("command_watchdog", f"no torque command for {age / 1e6:.1f}"
                                  f" ms (watchdog {self.config.command_watchdog_ns / 1e6:g} ms)",
                                  None, now_ns)
        if self.state is BridgeState.ENABLING and \
                now_ns - self._enabling_since_ns > self.config.enable_timeout_ns:
            states = ", ".join(f"node {link.node_id} {link.state}" for link in self.links)
            return self._trip("enable_timeout", f"drives not in OPERATION ENABLED after "
                              f"{self.config.enable_timeout:g} s: {states}", None, now_ns)
        if self.state is BridgeState.SOFT_START and self._ramp is not None:
            elapsed = self._ramp_elapsed()
            if elapsed > self._ramp.duration + self.config.enable_timeout + SOFT_START_SETTLE_S:
                assert feedback is not None
                error = np.abs(feedback.position - self._ramp.goal)
                return self._trip("soft_start", f"soft start did not reach its goal within "
                                  f"{elapsed:.1f} s (error {np.round(error, 4).tolist()} rad)",
                                  None, now_ns)
        return None

    def _escalate(self, kind: str, message: str, node_id: int | None,
                  now_ns: int) -> TripReason:
        """A trip; while holding after an earlier trip: give up the hold, quick stop."""
        if self._holding:
            self._holding = False
            logger.error("hold abandoned (%s: %s)", kind, message)
        return self._trip(kind, message, node_id, now_ns)

    def _age_ns(self, cycle: int) -> int:
        """Age, at the coming SYNC, of something that arrived in SYNC cycle ``cycle``.

        Counted in SYNC periods, not wall time (the wall clock is ``stall_timeout``'s): a
        late bridge cycle does not make the drives or the controller look late.
        """
        return (self._cycle + 1 - cycle) * int(self.config.sync_period_ns)

    def _pd_permille(self, q_ref: FloatArray, qd_ref: ArrayLike = 0.0) -> NDArray[np.int64]:
        """The bridge's PID on the freshest value of each drive (a complete sample may be
        several cycles old on a lossy link, and the loop must not run on it)."""
        if self._latest_feedback is None:
            return np.zeros(3, dtype=np.int64)
        q, qd = self._measured()
        tau = self._pd.torque(q, qd, q_ref, qd_ref)
        return self.units.joint_torque_to_permille(tau)[0]

    def _plan_outputs(self) -> list[tuple[_DriveLink, int, int]]:
        """(link, controlword, target torque) of every drive for this cycle."""
        state = self.state
        torques = np.zeros(3, dtype=np.int64)
        if state is BridgeState.TRIPPED and self._holding and self._hold_pose is not None:
            torques = self._pd_permille(self._hold_pose)
        elif state is BridgeState.SOFT_START and self._ramp is not None:
            q_ref, qd_ref = self._ramp.sample(self._ramp_elapsed())
            torques = self._pd_permille(q_ref, qd_ref)
        elif state is BridgeState.RUNNING:
            if self._manual_torque is not None:
                torques = self.units.joint_torque_to_permille(self._manual_torque)[0]
            elif self._armed:
                torques = self._command.copy()
            elif self._hold_pose is not None:
                torques = self._pd_permille(self._hold_pose)  # after the soft start
        torques, _ = self.i2t.clamp(torques)
        outputs = []
        for j, link in enumerate(self.links):
            torque = int(torques[j])
            if state is BridgeState.STOPPING or (state is BridgeState.TRIPPED
                                                 and not self._holding):
                cw, torque = State402.CW_QUICK_STOP, 0
            elif state is BridgeState.ENABLING or not self._enable_mask[j]:
                torque = 0
                cw = controlword_towards_enabled(link.state, link.controlword) \
                    if self._enable_mask[j] else State402.CW_DISABLE_VOLTAGE
            else:  # SOFT_START, RUNNING, holding
                cw = State402.CW_OPERATION_ENABLED
            link.controlword = cw
            link.target_torque = torque
            outputs.append((link, cw, torque))
        self._sent_permille = np.array([t for _, _, t in outputs], dtype=np.int64)
        return outputs

    def _advance_state(self, now_ns: int, trips: list[TripReason]) -> None:
        """ENABLING -> SOFT_START -> RUNNING."""
        if self.state is BridgeState.ENABLING and all(
            link.state == OPERATION_ENABLED
            for j, link in enumerate(self.links) if self._enable_mask[j]
        ):
            feedback = self._latest_feedback
            if self.config.soft_start and not self.config.bringup and feedback is not None:
                goal = self.soft_start_goal()
                self._ramp = SoftStartRamp(feedback.position, goal, self.config.soft_start_speed)
                self._ramp_start_ns = self._stamp_ns
                self._hold_pose = goal
                self._pd.reset()
                self._set_state(BridgeState.SOFT_START)
                logger.info("drives enabled: soft start %s -> %s rad in %.2f s",
                            np.round(feedback.position, 4).tolist(),
                            np.round(goal, 4).tolist(), self._ramp.duration)
            else:
                self._hold_pose = None
                self._set_state(BridgeState.RUNNING)
                logger.info("all drives in OPERATION ENABLED: running")
        elif self.state is BridgeState.SOFT_START and self._ramp is not None:
            elapsed = self._ramp_elapsed()
            feedback = self._latest_feedback
            if elapsed >= self._ramp.duration and feedback is not None and np.all(
                    np.abs(feedback.position - self._ramp.goal)
                    < self.config.soft_start_tolerance):
                self._ramp = None
                self._set_state(BridgeState.RUNNING)
                logger.info("soft start done in %.2f s (error %s rad): running, holding the "
                            "pose until the first command", elapsed,
                            np.round(feedback.position - self._hold_pose, 5).tolist())

    def _ramp_elapsed(self) -> float:
        """Seconds since the soft start began, in stamps (wall-clock slots in realtime)."""
        return (self._stamp_ns - self._ramp_start_ns) / 1e9

    def soft_start_goal(self) -> FloatArray:
        """The soft start's target: the trajectory's first point, or soft_start_target."""
        if self._soft_start_goal is None:
            if self.config.soft_start_to_path_start:
                from delta_traj.kinematics import DeltaGeometry
                from delta_traj.trajectory import path_start_joints

                goal = path_start_joints(DeltaGeometry.from_config(self.robot), load_scenarios())
            else:
                goal = np.asarray(self.config.soft_start_target, dtype=float)
            self._soft_start_goal = np.asarray(goal, dtype=float)
        return self._soft_start_goal

    def _check_stop_confirmation(self, now_ns: int) -> StopOutcome | None:
        """After a quick stop: every statusword of a later TPDO in a stopped state?"""
        since = self._stop_since_cycle
        if since is None:
            return None
        states = {}
        for link in self.links:
            fresh = link.statusword_cycle > since
            states[link.node_id] = link.state if fresh else "no statusword yet"
        stopped = all(s in STOPPED_STATES or s == FAULT for s in states.values())
        if not stopped and now_ns < self._stop_deadline_ns:
            return None
        self._stop_since_cycle = None
        outcome = _stop_outcome(stopped, "TPDO", states)
        self.stop_outcome = outcome
        (logger.info if stopped else logger.error)("stop %s", outcome.text)
        if not stopped:
            self._in_background(self._read_back_statuswords)
        return outcome

    # ------------------------------------------------------------------ transmit
    def _transmit(self, outputs: list[tuple[_DriveLink, int, int]], now_ns: int,
                  stamp_ns: int, sync_wall: float | None = None, heartbeat: bool = False) -> None:
        network = self.network
        assert network is not None
        failed = not self._send_rpdos(outputs, skip_repeats=self._commands_on_arrival)
        with self._lock:
            self._cycle += 1
            self._sync_log.append((self._cycle, time.time() if sync_wall is None else sync_wall,
                                   stamp_ns))
            self.counters["cycles"] += 1
        if sync_wall is None:
            try:
                network.sync.transmit()
                self._sync_sent_ns.append(time.monotonic_ns())
            except (can.CanError, OSError) as exc:
                failed = True
                self.counters["send_errors"] += 1
                logger.warning("SYNC failed: %s", exc)
        else:
            self._sync_sent_ns.append(round(sync_wall * 1e9))
        if heartbeat and not self._send_heartbeat():
            failed = True
        self._send_error_streak = self._send_error_streak + 1 if failed else 0
        if self._send_error_streak >= MAX_CONSECUTIVE_SEND_ERRORS:
            with self._lock:
                if self.state in ACTIVE_STATES:
                    reason = self._trip("bus_error", f"CAN send failed {self._send_error_streak}"
                                        " cycles in a row", None, now_ns)
                else:
                    reason = None
            if reason is not None:
                for callback in self._trip_callbacks:
                    callback(reason)

    def _send_heartbeat(self) -> bool:
        """The bridge's heartbeat (NMT state operational); False on a CAN error."""
        network = self.network
        if network is None:
            return False
        try:
            network.send_message(HEARTBEAT_COB_BASE + self.config.master_node_id,
                                 bytes([NMT_STATE_OPERATIONAL]))
            return True
        except (can.CanError, OSError) as exc:
            self.counters["send_errors"] += 1
            logger.warning("heartbeat failed: %s", exc)
            return False

    def _send_rpdos(self, outputs: list[tuple[_DriveLink, int, int]],
                    skip_repeats: bool = False) -> bool:
        """Controlword + target torque into each RPDO1 and send it; False on a CAN error.

        ``skip_repeats``: do not send a drive the same values it got since the last SYNC
        (already sent by :meth:`set_command`).
        """
        ok = True
        network = self.network
        with self._tx_lock:
            for link, cw, torque in outputs:
                if skip_repeats and link.last_sent == (cw, torque, self._cycle):
                    continue
                try:
                    if link.rpdo_struct is not None and network is not None:
                        network.send_message(link.rpdo_map.cob_id,  # type: ignore[union-attr]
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
        """Block until the bridge is in ``state`` (needs the realtime cycle or steps)."""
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

    @property
    def holding(self) -> bool:
        return self._holding

    # ------------------------------------------------------------------ realtime
    def start_realtime(self) -> None:
        """Start the SYNC source (``sync_source``) that runs :meth:`step`, and the supervisor.

        Sets the process's GIL switch interval to :data:`GIL_SWITCH_INTERVAL_S` (a global
        side effect, the price of a 1 kHz Python cycle next to the CAN receive thread).
        """
        if self.state not in CYCLING_STATES:
            raise BridgeStateError(f"start_realtime() in state {self.state.value}")
        if self._thread is not None or self._external_sync_active:
            return
        # Stamps go on after those of any earlier stepping (plant time never goes back).
        self._stamp_origin_ns = self._cycle_stamp() + int(self.config.sync_period_ns) \
            if self._sync_log else 0
        if sys.getswitchinterval() > GIL_SWITCH_INTERVAL_S:
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        self._stop.clear()
        self._last_cycle_ns = 0
        source = self.config.sync_source
        if source == "bridge_thread":
            self._thread = threading.Thread(target=self._run, name="delta_can_sync",
                                            daemon=True)
            self._thread.start()
        else:
            self._first_sync_wall = None
            self._last_slot = -1
            self._external_sync_active = True
            if source == "kernel":
                self._start_kernel_sync()
            else:
                self._start_drive_sync()
        self._supervisor = threading.Thread(target=self._supervise, name="delta_can_watch",
                                            daemon=True)
        self._supervisor.start()

    def _start_kernel_sync(self) -> None:
        network = self.network
        assert network is not None and network.bus is not None
        msg = can.Message(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)
        try:
            self._sync_task = network.bus.send_periodic(msg, self.config.sync_period)
        except (can.CanError, OSError, ValueError, NotImplementedError) as exc:
            self._external_sync_active = False
            raise BridgeError(f"send_periodic SYNC on {self.config.interface} failed: "
                              f"{exc}") from None
        logger.info("SYNC from %s.send_periodic every %g ms (%s)", type(network.bus).__name__,
                    self.config.sync_period * 1e3, type(self._sync_task).__name__)

    def _producer_link(self) -> _DriveLink:
        for link in self.links:
            if link.node_id == self.config.sync_producer:
                return link
        raise BridgeError(f"SYNC producer node {self.config.sync_producer} is not a drive")

    def _start_drive_sync(self) -> None:
        link = self._producer_link()
        with self._sdo_lock:
            self._sdo_write(link, OD_SYNC_COB_ID, SYNC_GENERATE_BIT | SYNC_COB_ID,
                            "COB-ID SYNC (generate)")
        logger.info("SYNC from node %d (0x1005 = 0x%08X, 0x1006 = %d us)", link.node_id,
                    SYNC_GENERATE_BIT | SYNC_COB_ID, round(self.config.sync_period * 1e6))

    def _on_sync_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """A SYNC on the bus (kernel / drive source): run the cycle (receive thread)."""
        if not self._external_sync_active or self.state not in CYCLING_STATES:
            return
        period = self.config.sync_period
        if self._first_sync_wall is None:
            self._first_sync_wall = timestamp
        slot = self._last_slot + 1 if self.config.virtual_drives else round(
            (timestamp - self._first_sync_wall) / period)  # as in _run
        if slot <= self._last_slot:
            slot = self._last_slot + 1  # a timestamp jitter larger than half a period
        if self._last_slot >= 0 and slot > self._last_slot + 1:
            self.counters["overruns"] += slot - self._last_slot - 1
        self._last_slot = slot
        try:
            self.step(now_ns=time.monotonic_ns(), sync_wall=timestamp,
                      stamp_ns=self._stamp_origin_ns + step_stamp_ns(slot,
                                                                     self.config.sync_period_ns))
        except BridgeStateError:
            pass  # closing
        except Exception:
            logger.exception("bridge cycle failed")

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
        count = 0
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
            # Plant time k * h: k the wall-clock slot (skipped slots counted: the robot moved
            # meanwhile), or with hosted simulated drives the SYNC count (their plant steps
            # once per SYNC, as the realtime simulator's does per step).
            slot = count if self.config.virtual_drives else (next_ns - start_ns) // period
            count += 1
            stamp = self._stamp_origin_ns + step_stamp_ns(slot, period)
            try:
                self.step(now_ns=now, stamp_ns=stamp)
            except BridgeStateError:
                return
            except Exception:  # keep cycling; the safety checks will trip
                logger.exception("bridge cycle failed")
            if self.config.sync_pacing == "command" and self._wait_for_pace(stamp):
                # The next SYNC once this one is answered, a period after this SYNC at
                # the earliest (plant time = SYNC count: nothing is late).
                next_ns = max(now + period, time.monotonic_ns())
                continue
            next_ns += period

    def _paced(self, stamp: int, cycle: int) -> bool | None:
        """What the SYNC of ``cycle`` (stamped ``stamp``) waits for under ``sync_pacing:
        command``, under the lock: True once it is there, None when nothing is awaited."""
        if self._stop.is_set():
            return True
        if self.state is BridgeState.RUNNING:
            return self._answered_stamp >= stamp
        if self.state in (BridgeState.ENABLING, BridgeState.SOFT_START):
            return self._feedback_cycle >= cycle
        return None

    def _wait_for_pace(self, stamp: int) -> bool:
        """``sync_pacing: command``: the lockstep simulator's timing over CAN. Running, wait
        for the command answering the sample stamped ``stamp``; enabling and in the soft
        start, for every drive's TPDOs of this SYNC (the state machine and the soft start's
        PID then see each SYNC's feedback, as in a stepped run: the same start every run).
        At most ``pacing_timeout`` (counted, logged), the heartbeat sent meanwhile (the
        bridge is alive, the drives must not react). False when nothing is awaited
        (tripped, stopping: the pace is then the wall clock's)."""
        deadline = time.monotonic() + self.config.pacing_timeout
        slice_s = self.config.heartbeat_period / 2 if self.config.heartbeat_period > 0 \
            else self.config.pacing_timeout
        with self._lock:
            cycle = self._cycle
        while True:
            with self._lock:
                paced = self._paced(stamp, cycle)
                if paced is None:
                    return False
                if not paced:
                    condition = self._answered if self.state is BridgeState.RUNNING \
                        else self._feedback_ready
                    paced = condition.wait_for(
                        lambda: self._paced(stamp, cycle) is not False,
                        max(0.0, min(slice_s, deadline - time.monotonic())))
                    if self._paced(stamp, cycle) is None:
                        return False
            if paced:
                return True
            if time.monotonic() >= deadline:
                self.counters["pacing_timeouts"] += 1
                logger.warning("sync_pacing: nothing came for the SYNC of cycle %d (stamp "
                               "%.3f s, %s) within %.1f s; next SYNC", cycle,
                               (stamp - self._stamp_origin_ns) / 1e9, self.state.value,
                               self.config.pacing_timeout)
                return True
            self._send_heartbeat()

    def _supervise(self) -> None:
        """Trip when no cycle comes (a hung SYNC thread, a SYNC source that died)."""
        period = min(SUPERVISOR_PERIOD_S, self.config.stall_timeout / 4)
        last_poll = 0.0
        while not self._stop.wait(period):
            now = time.monotonic_ns()
            if time.monotonic() - last_poll > BUS_STATE_POLL_S:
                last_poll = time.monotonic()
                self._poll_bus_state()
            with self._tx_lock:
                with self._lock:
                    last = self._last_cycle_ns
                    if not last or (self.state not in ACTIVE_STATES and not self._holding):
                        continue
                    gap = now - last
                    if gap <= self.config.stall_timeout_ns:
                        continue
                    source = "no SYNC" if self._external_sync_active else "no bridge cycle"
                    reason = self._escalate("stall", f"{source} for {gap / 1e6:.1f} ms on the "
                                            f"wall clock (stall_timeout "
                                            f"{self.config.stall_timeout * 1e3:g} ms)", None,
                                            now)
                    self._holding = False  # no cycle: nobody would run the hold
                    outputs = self._plan_outputs()
                self._send_rpdos(outputs)  # quick stop now, without waiting for a cycle
            for callback in self._trip_callbacks:
                with contextlib.suppress(Exception):
                    callback(reason)

    def stop_realtime(self) -> None:
        """Stop the SYNC source and the supervisor (the drives see no more SYNC from us)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
        supervisor, self._supervisor = self._supervisor, None
        if supervisor is not None and supervisor is not threading.current_thread():
            supervisor.join(timeout=2.0)
        if self._external_sync_active:
            self._external_sync_active = False
            task, self._sync_task = self._sync_task, None
            if task is not None:
                with contextlib.suppress(Exception):
                    task.stop()
            if self.config.sync_source == "drive":
                with self._sdo_lock, contextlib.suppress(BridgeError):
                    self._sdo_write(self._producer_link(), OD_SYNC_COB_ID, SYNC_COB_ID,
                                    "COB-ID SYNC (stop generating)")

    # ------------------------------------------------------------------ status
    def sync_statistics(self) -> tuple[float, float, float]:
        """(rate Hz, period std us, max |period - nominal| us) of the last SYNCs."""
        sent = list(self._sync_sent_ns)
        if len(sent) < 3:
            return math.nan, math.nan, math.nan
        periods = np.diff(np.asarray(sent, dtype=np.int64)).astype(float)
        nominal = float(self.config.sync_period_ns)
        return (1e9 / float(np.mean(periods)), float(np.std(periods)) / 1e3,
                float(np.max(np.abs(periods - nominal))) / 1e3)

    def sync_periods_us(self) -> NDArray[np.float64]:
        """The periods between the last SYNCs (sent or received), microseconds."""
        return np.diff(np.asarray(list(self._sync_sent_ns), dtype=np.int64)) / 1e3

    def feedback_latency_us(self) -> tuple[float, float, float]:
        """(p50, p99, max) of SYNC -> the cycle's last TPDO received, microseconds."""
        samples = np.asarray(list(self._feedback_latency_s), dtype=float)
        if samples.size == 0:
            return math.nan, math.nan, math.nan
        p50, p99 = np.percentile(samples, [50, 99])
        return float(p50) * 1e6, float(p99) * 1e6, float(samples.max()) * 1e6

    def status(self) -> BridgeStatus:
        rate, std_us, max_dev_us = self.sync_statistics()
        latency = self.feedback_latency_us()
        i2t = self.i2t.rms_fraction()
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
                    configured=link.configured, error_code=link.error_code,
                    error_text=error_code_text(link.error_code) if link.error_code else "",
                    identity=link.identity, i2t_fraction=float(i2t[j]),
                )
                for j, link in enumerate(self.links)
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
                sync_source=self.config.sync_source, holding=self._holding,
                stop_outcome=self.stop_outcome, error_frames=c["error_frames"],
                error_passive=c["error_passive"], bus_off_events=c["bus_off_events"],
                tx_flushes=c["tx_flushes"], i2t_limited=c["i2t_limited"],
                longest_cycle_gap_ms=self._longest_gap_ns / 1e6,
                pacing_timeouts=c["pacing_timeouts"],
            )

    # ------------------------------------------------------------------ shutdown
    def _read_back_statuswords(self) -> StopOutcome:
        """Each drive's statusword by SDO; a drive not stopped gets quick stop by SDO."""
        states: dict[int, str] = {}
        for link in self.links:
            try:
                state = cia402_state(self._sdo_read(link, OD_STATUSWORD, "statusword"))
                if state not in STOPPED_STATES and state != FAULT:
                    logger.warning("node %d still %s after the stop: quick stop by SDO",
                                   link.node_id, state)
                    self._sdo_write(link, OD_CONTROLWORD, State402.CW_QUICK_STOP, "controlword")
                    state = cia402_state(self._sdo_read(link, OD_STATUSWORD, "statusword"))
            except DriveSetupError as exc:
                state = f"unknown ({exc})"
            states[link.node_id] = state
        stopped = all(s in STOPPED_STATES or s == FAULT for s in states.values())
        outcome = _stop_outcome(stopped, "SDO", states)
        self.stop_outcome = outcome
        (logger.info if stopped else logger.error)("stop %s", outcome.text)
        return outcome

    def close(self) -> StopOutcome | None:
        """Quick stop every drive, confirm by statusword (TPDO, then SDO), NMT pre-op, close.

        Returns the outcome of the SDO read-back (None when the drives were never enabled).
        """
        network = self.network
        if network is None:
            self.stop_realtime()
            self._set_state(BridgeState.CLOSED)
            return None
        outcome = None
        cycling = self._thread is not None or self._external_sync_active
        enabled = self.state in (*ACTIVE_STATES, BridgeState.TRIPPED)
        if enabled:
            with self._tx_lock:
                with self._lock:
                    self._holding = False
                    self._manual_torque = None
                    self._stop_since_cycle = self._cycle
                    self._stop_deadline_ns = time.monotonic_ns() + round(
                        self.config.stop_confirm_timeout * 1e9)
                    self._set_state(BridgeState.STOPPING)
                    outputs = self._plan_outputs()
                self._send_rpdos(outputs)  # at once; the cycle repeats it
            if cycling:
                deadline = time.monotonic() + self.config.stop_confirm_timeout
                while time.monotonic() < deadline and self._stop_since_cycle is not None:
                    time.sleep(0.002)
            else:
                with contextlib.suppress(Exception):  # stepped: one cycle for the RPDOs
                    self._transmit(outputs, time.monotonic_ns(), self._cycle_stamp())
        self.stop_realtime()
        if enabled:
            with self._sdo_lock:
                outcome = self._read_back_statuswords()
        for link in self.links:
            with contextlib.suppress(Exception):
                link.node.nmt.state = "PRE-OPERATIONAL"
        self.network = None
        try:
            network.disconnect()
        except Exception:  # closing anyway
            logger.exception("CAN disconnect failed")
        self._set_state(BridgeState.CLOSED)
        return outcome


def _stop_outcome(stopped: bool, how: str, states: dict[int, str]) -> StopOutcome:
    listing = ", ".join(f"node {n} {s}" for n, s in states.items())
    text = (f"confirmed by {how}: {listing}" if stopped
            else f"NOT confirmed by {how}: {listing}")
    return StopOutcome(stopped, how, states, text)


class _ErrorFrameListener(can.Listener):
    """Hands CAN error frames to the bridge (canopen's own listener drops them)."""

    def __init__(self, bridge: DriveBridge) -> None:
        self.bridge = bridge

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.bridge._on_error_frame(msg)

    def on_error(self, exc: Exception) -> None:
        logger.error("CAN receive error: %s", exc)


__all__ = [
    "ACTIVE_STATES",
    "BridgeConfig",
    "BridgeError",
    "BridgeState",
    "BridgeStatus",
    "CommandError",
    "DriveBridge",
    "DriveNotRespondingError",
    "DriveSetupError",
    "JointFeedback",
    "PdoLayout",
    "StopOutcome",
    "TripReason",
    "default_eds_path",
]
