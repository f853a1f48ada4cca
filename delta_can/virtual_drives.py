"""Three simulated CiA 402 torque drives on a python-can bus (``delta_virtual_drives``).

Each drive is a ``canopen.LocalNode`` with the object dictionary of the shipped EDS
(``config/can/delta_drive.eds``): its SDO server answers the bridge's configuration, its
NMT slave follows NMT commands (boot-up message, PRE-OPERATIONAL, OPERATIONAL), its EMCY
producer reports faults. What a real drive's firmware does on top, this module does:

* reads its own PDO communication and mapping objects (0x1400.., 0x1600.., 0x1800..,
  0x1A00..) as the bridge has written them through SDO, and packs / unpacks its PDOs with
  that mapping;
* on each SYNC (COB-ID 0x80): steps the physics over the cycle that just ended (one
  communication cycle 0x1006, 1 ms by default) under the torque each drive applied during
  it, then, when NMT OPERATIONAL, applies the synchronous RPDO data received since the last
  SYNC (controlword -> :class:`Cia402StateMachine`, target torque) and transmits its
  synchronous TPDOs with the state *at* this SYNC;
* applies asynchronous RPDOs (transmission type 254/255) on arrival. The torque of a cycle
  is then the time-weighted mean of the values applied during it (arrival times measured on
  the wall clock), or, with ``ideal_latency`` (stepped tests), the last value received: a
  command answering the sample of SYNC k acts over [t_k, t_k+1], the lockstep simulator's
  zero-delay semantics. Synchronous RPDOs (1..240) act from the next SYNC: one cycle of
  dead time more;
* reports position actual 0x6064 (motor counts), velocity actual 0x606C (counts/s),
  torque actual 0x6077 (per mille), statusword 0x6041, mode display 0x6061, also by SDO.

Only synchronous TPDOs (transmission type 0..240) are produced; event-driven TPDOs
(254/255) are not simulated. The three drives share one plant: the independent-joint model
of :mod:`delta_can.drive_model` (default) or the PyBullet plant (``--plant pybullet``).

Faults for tests: :meth:`VirtualDriveSet.inject_fault` (FAULT state, optional EMCY),
:meth:`VirtualDriveSet.send_emcy`, :meth:`VirtualDriveSet.mute` (stop a drive's TPDOs).
A drive also faults itself (EMCY 0x8400) when its joint exceeds ``joint_limits.max_velocity``.

ROS-free: the process is a CAN device, not a ROS node.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import signal
import struct
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
from numpy.typing import ArrayLike

from delta_can.cia import (
    EMCY_GENERIC,
    EMCY_HEARTBEAT,
    EMCY_OVERCURRENT,
    EMCY_SPEED,
    ERROR_REGISTER_COMMUNICATION,
    ERROR_REGISTER_GENERIC,
    HEARTBEAT_COB_BASE,
    NMT_COB_ID,
    OD_ABORT_CONNECTION,
    OD_CONSUMER_HEARTBEAT,
    OD_CONTROLWORD,
    OD_CYCLE_PERIOD,
    OD_ENCODER_RESOLUTION,
    OD_ERROR_CODE,
    OD_ERROR_REGISTER,
    OD_GEAR_RATIO,
    OD_MAX_TORQUE,
    OD_MODE,
    OD_MODE_DISPLAY,
    OD_POSITION_ACTUAL,
    OD_RATED_TORQUE,
    OD_STATUSWORD,
    OD_SYNC_COB_ID,
    OD_TARGET_TORQUE,
    OD_TORQUE_ACTUAL,
    OD_TORQUE_DEMAND,
    OD_VELOCITY_ACTUAL,
    SYNC_COB_ID,
    SYNC_GENERATE_BIT,
    pdo_struct,
)
from delta_can.config import parse_bus_options
from delta_can.drive_model import (
    FAULT,
    MODE_CYCLIC_SYNCHRONOUS_TORQUE,
    OPERATION_ENABLED,
    Cia402StateMachine,
    IndependentJointPlant,
    JointSample,
    PyBulletPlantAdapter,
)
from delta_can.units import INT16_MAX, DriveUnits
from delta_common.config import ConfigError, config_dir, load_scenarios
from delta_common.robot_config import RobotConfig, as_robot_config, load_robot_config

logger = logging.getLogger("delta_can.virtual_drives")

#: Default drive node IDs.
DEFAULT_NODE_IDS = (1, 2, 3)
DEFAULT_PERIOD_S = 0.001
#: A SYNC this many periods late steps the plant at most this often (a stall beyond it
#: is not simulated as time).
MAX_CATCH_UP_STEPS = 200
#: The heartbeat consumer checks this long after a deadline at most (s) ...
CONSUMER_CHECK_PERIOD_S = 0.001
#: ... and at least this often while no producer is watched (s).
CONSUMER_IDLE_PERIOD_S = 0.05


def default_eds_path() -> Path:
    """The EDS shipped with the package (``config/can/delta_drive.eds``)."""
    return config_dir() / "can" / "delta_drive.eds"


class VirtualDriveError(RuntimeError):
    """The simulated drives cannot run as asked (bad node ID, no bus, ...)."""


@dataclass
class _PdoLayout:
    """One PDO map of a drive, as last read from its own object dictionary.

    ``packer`` packs the mapped values in one ``struct`` call (the cyclic path); it is
    None when an entry is not a whole 8/16/32-bit integer, and canopen's own
    ``PdoVariable.raw`` packing is used instead.
    """

    pdo_map: canopen.pdo.PdoMap
    sync_every: int  # transmit every n-th SYNC (transmission type 1..240); 0 = not sync
    indices: tuple[int, ...] = ()
    packer: struct.Struct | None = None
    counter: int = 0

    @classmethod
    def of(cls, pdo_map: canopen.pdo.PdoMap, sync_every: int) -> _PdoLayout:
        layout = pdo_struct(pdo_map)
        if layout is None:
            return cls(pdo_map, sync_every)
        return cls(pdo_map, sync_every, layout[0], layout[1])


class VirtualDrive:
    """One simulated drive: a LocalNode, its CiA 402 state machine and its PDO handling."""

    def __init__(self, node_id: int, eds_path: str | Path, units: DriveUnits,
                 period_s: float = DEFAULT_PERIOD_S, *, ideal_latency: bool = False,
                 lock: threading.RLock | None = None) -> None:
        if not 1 <= int(node_id) <= 127:
            raise VirtualDriveError(f"CANopen node ID must be 1..127, got {node_id}")
        self.node_id = int(node_id)
        self.node = canopen.LocalNode(self.node_id, str(eds_path))
        self.units = units
        self.machine = Cia402StateMachine()
        self.mode = 0
        self.target_torque = 0  # per mille, last received
        self.applied_torque = 0  # per mille, applied now
        self.ideal_latency = bool(ideal_latency)
        self.lock = lock or threading.RLock()
        self._interval_start = time.perf_counter()
        self._segments: list[tuple[float, int]] = [(0.0, 0)]  # (s since SYNC, per mille)
        self.max_torque = int(self.node.object_dictionary[OD_MAX_TORQUE].default)
        self.muted = False
        self.pdo_dirty = True
        self.tpdos: list[_PdoLayout] = []
        self.rpdo_sync: dict[int, bool] = {}  # cob_id -> synchronous
        self.rpdo_structs: dict[int, tuple[tuple[int, ...], struct.Struct]] = {}
        self.pending: dict[int, int] = {}  # RPDO values waiting for the next SYNC
        self.sample = JointSample(np.zeros(3), np.zeros(3), np.zeros(3))
        self.position_counts = 0
        self.velocity_units = 0
        self.default_period_s = float(period_s)
        self.cycle_period_s = float(period_s)
        #: Heartbeat consumer (0x1016): producer node ID -> [time s, last heartbeat
        #: (monotonic s) or None before the first one: CiA 301 starts watching then].
        self.consumers: dict[int, list[Any]] = {}
        self.heartbeat_events = 0
        #: Called with this drive when 0x1016 or 0x1005 change (the set subscribes /
        #: starts the SYNC producer).
        self.on_change: Any = None
        self.node.add_read_callback(self._on_sdo_read)
        self.node.add_write_callback(self._on_sdo_write)
        for pdo_map in self.node.rpdo.map.values():
            pdo_map.add_callback(self._on_rpdo)

    def power_cycle(self) -> None:
        """A drive restart: every object back to the EDS default, state machine from power-up.

        The NMT boot-up (message, PRE-OPERATIONAL) is sent by :meth:`VirtualDriveSet.reboot`.
        """
        with self.lock:
            self.node.data_store.clear()
            self.machine = Cia402StateMachine()
            self.mode = 0
            self.target_torque = 0
            self.applied_torque = 0
            self.max_torque = int(self.node.object_dictionary[OD_MAX_TORQUE].default)
            self.pending = {}
            self.pdo_dirty = True
            self.consumers = {}
            self.cycle_period_s = self.default_period_s
            self._segments = [(0.0, 0)]

    # ------------------------------------------------------------ SDO hooks
    def set_sample(self, sample: JointSample, counts: int, velocity: int) -> None:
        """The joint state at this SYNC, with its motor counts and velocity units."""
        self.sample = sample
        self.position_counts = counts
        self.velocity_units = velocity

    def _live_value(self, index: int) -> int | None:
        if index == OD_STATUSWORD:
            return self.machine.statusword
        if index == OD_MODE_DISPLAY:
            return self.mode
        if index == OD_POSITION_ACTUAL:
            return self.position_counts
        if index == OD_VELOCITY_ACTUAL:
            return self.velocity_units
        if index == OD_TORQUE_ACTUAL:
            return int(self.applied_torque)
        if index == OD_TORQUE_DEMAND:
            return int(self.applied_torque)
        if index == OD_ERROR_CODE:
            return self.machine.fault_code
        if index == OD_MODE:
            return self.mode
        if index == OD_TARGET_TORQUE:
            return self.target_torque
        if index == OD_MAX_TORQUE:
            return self.max_torque
        return None

    def _on_sdo_read(self, index: int, subindex: int, od: Any) -> int | None:
        return self._live_value(index) if subindex == 0 else None

    def _on_sdo_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        if 0x1400 <= index <= 0x1BFF:
            self.pdo_dirty = True
            return
        if index == OD_CONSUMER_HEARTBEAT and subindex > 0:
            self._set_consumer(subindex, int(od.decode_raw(data)))
            return
        if index == OD_SYNC_COB_ID:
            if self.on_change is not None:
                self.on_change(self, sync_cob_id=int(od.decode_raw(data)))
            return
        if index == OD_CYCLE_PERIOD:
            period_us = int(od.decode_raw(data))
            self.cycle_period_s = period_us / 1e6 if period_us > 0 else self.default_period_s
            return
        if index in (OD_CONTROLWORD, OD_MODE, OD_TARGET_TORQUE, OD_MAX_TORQUE):
            with self.lock:
                self._apply(index, od.decode_raw(data))
                self._update_applied()

    def _set_consumer(self, subindex: int, entry: int) -> None:
        """0x1016:n = node ID << 16 | time in ms (CiA 301); 0 time or ID disables it."""
        producer, time_ms = (entry >> 16) & 0x7F, entry & 0xFFFF
        with self.lock:
            # One entry per producer: drop what this sub-index watched before.
            previous = self.node.sdo[OD_CONSUMER_HEARTBEAT][subindex].raw
            self.consumers.pop((previous >> 16) & 0x7F, None)
            if producer and time_ms:
                self.consumers[producer] = [time_ms / 1000.0, None]
        if self.on_change is not None:
            self.on_change(self)

    def heartbeat_received(self, producer: int, now: float) -> None:
        entry = self.consumers.get(producer)
        if entry is not None:
            entry[1] = now

    def check_heartbeats(self, now: float) -> None:
        """A watched producer silent for longer than its time: EMCY 0x8130, then 0x6007."""
        for producer, entry in list(self.consumers.items()):
            time_s, last = entry
            if last is None or now - last <= time_s:
                continue
            entry[1] = None  # watch again from the next heartbeat (CiA 301)
            self.heartbeat_lost(producer, now - last)

    def heartbeat_lost(self, producer: int, silent_s: float) -> None:
        """The heartbeat event: EMCY 0x8130, the 0x6007 reaction, no torque (CiA 301/402)."""
        self.heartbeat_events += 1
        option = int(self.node.sdo[OD_ABORT_CONNECTION].raw)
        register = ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION
        self.node.data_store.setdefault(OD_ERROR_REGISTER, {})[0] = bytes([register])
        self.node.emcy.send(EMCY_HEARTBEAT, register)
        with self.lock:
            before = self.machine.state
            if option == 1:
                self.machine.raise_fault(EMCY_HEARTBEAT)
            elif option == 2:
                self.machine.apply_controlword(0x0000)  # disable voltage
            elif option == 3 and before == OPERATION_ENABLED:
                self.machine.apply_controlword(0x0002)  # quick stop
            self._update_applied()
            after = self.machine.state
        logger.warning("drive %d: heartbeat of node %d lost (silent %.1f ms): EMCY 0x8130, "
                       "0x6007 = %d, %s -> %s", self.node_id, producer, silent_s * 1e3, option,
                       before, after)

    def _apply(self, index: int, value: int) -> None:
        if index == OD_CONTROLWORD:
            before = self.machine.state
            after = self.machine.apply_controlword(value)
            if before == FAULT and after != FAULT:
                self.node.sdo[OD_ERROR_REGISTER].raw = 0
                self.node.emcy.reset()
            if before != after:
                logger.info("drive %d: %s -> %s", self.node_id, before, after)
        elif index == OD_MODE:
            self.mode = int(value)
        elif index == OD_TARGET_TORQUE:
            self.target_torque = int(value)
        elif index == OD_MAX_TORQUE:
            self.max_torque = max(0, min(int(value), INT16_MAX))

    # ------------------------------------------------------------ PDO handling
    def reload_pdo_configuration(self) -> None:
        """Read the drive's own PDO objects (as written by the bridge) into its PDO maps."""
        network = self.node.network
        self.node.rpdo.read()
        self.node.tpdo.read()
        self.rpdo_sync = {
            m.cob_id: (m.trans_type is not None and m.trans_type <= 240)
            for m in self.node.rpdo.map.values()
            if m.enabled
        }
        self.rpdo_structs = {
            m.cob_id: layout
            for m in self.node.rpdo.map.values()
            if m.enabled and (layout := pdo_struct(m)) is not None
        }
        self.tpdos = []
        for pdo_map in self.node.tpdo.map.values():
            # A drive does not listen to its own TPDOs (udp_multicast echoes them back).
            if pdo_map.cob_id in network.subscribers and pdo_map.on_message in (
                network.subscribers[pdo_map.cob_id]
            ):
                network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)
            if pdo_map.enabled:
                trans = int(pdo_map.trans_type or 0)
                every = max(1, trans) if trans <= 240 else 0
                self.tpdos.append(_PdoLayout.of(pdo_map, every))
        self.pdo_dirty = False

    def _on_rpdo(self, pdo_map: canopen.pdo.PdoMap) -> None:
        if self.node.nmt.state != "OPERATIONAL":
            return
        layout = self.rpdo_structs.get(pdo_map.cob_id)
        if layout is not None and len(pdo_map.data) == layout[1].size:
            values = dict(zip(layout[0], layout[1].unpack(pdo_map.data), strict=True))
        else:
            values = {var.index: int(var.raw) for var in pdo_map if var.length}
        with self.lock:
            if self.rpdo_sync.get(pdo_map.cob_id, True):
                self.pending.update(values)  # synchronous: applied at the next SYNC
            else:
                for index in (OD_MODE, OD_CONTROLWORD, OD_TARGET_TORQUE):
                    if index in values:
                        self._apply(index, values[index])
                self._update_applied()  # asynchronous (254/255): applied on arrival

    def _update_applied(self) -> None:
        """The torque the current loop applies now: the clamped target, in OE and mode 10."""
        if self.machine.torque_enabled and self.mode == MODE_CYCLIC_SYNCHRONOUS_TORQUE:
            limit = min(self.max_torque, INT16_MAX)
            applied = max(-limit, min(limit, self.target_torque))
        else:
            applied = 0
        if applied != self.applied_torque:
            self.applied_torque = applied
            since = 0.0 if self.ideal_latency else time.perf_counter() - self._interval_start
            self._segments.append((since, applied))

    def interval_torque(self, start_s: float, end_s: float) -> float:
        """Mean applied torque (per mille) over ``[start_s, end_s]`` since the last SYNC.

        With ``ideal_latency`` (stepped tests) a command that arrived during the interval
        counts for all of it: the zero-delay semantics of the lockstep simulator.
        """
        if self.ideal_latency or end_s <= start_s or len(self._segments) == 1:
            return float(self.applied_torque)
        total = 0.0
        for (t0, value), (t1, _) in zip(self._segments, [*self._segments[1:], (end_s, 0)],
                                        strict=True):
            lo, hi = min(max(t0, start_s), end_s), min(max(t1, start_s), end_s)
            total += value * (hi - lo)
        return total / (end_s - start_s)

    def start_interval(self, now: float) -> None:
        self._interval_start = now
        self._segments = [(0.0, self.applied_torque)]

    def on_sync(self) -> None:
        """Latch the synchronous RPDO data received since the last SYNC."""
        if self.pdo_dirty:
            self.reload_pdo_configuration()
        pending, self.pending = self.pending, {}
        for index in (OD_MODE, OD_CONTROLWORD, OD_TARGET_TORQUE):
            if index in pending:
                self._apply(index, pending[index])
        self._update_applied()

    def transmit_tpdos(self) -> int:
        """Send the synchronous TPDOs due at this SYNC; return how many were sent."""
        if self.muted:
            return 0
        sent = 0
        for layout in self.tpdos:
            if not layout.sync_every:
                continue
            layout.counter += 1
            if layout.counter < layout.sync_every:
                continue
            layout.counter = 0
            if layout.packer is not None:
                values = [self._live_value(i) for i in layout.indices]
                data = layout.packer.pack(*(0 if v is None else v for v in values))
                self.node.network.send_message(layout.pdo_map.cob_id, data)
            else:
                for var in layout.pdo_map:
                    if var.length:
                        value = self._live_value(var.index)
                        if value is not None:
                            var.raw = value
                layout.pdo_map.transmit()
            sent += 1
        return sent

    def fault(self, code: int, send_emcy: bool) -> None:
        self.machine.raise_fault(code)
        self._update_applied()
        self.node.data_store.setdefault(OD_ERROR_REGISTER, {})[0] = bytes([0x01])
        if send_emcy:
            self.node.emcy.send(code, 0x01)
        logger.warning("drive %d: FAULT 0x%04X", self.node_id, code)


class VirtualDriveSet:
    """Three :class:`VirtualDrive` on one canopen network, sharing one plant.

    Use :meth:`attach` (an existing python-can bus) or :meth:`connect` (bus from interface
    arguments), then :meth:`boot`; the drives answer SYNC from then on, in the network's
    notifier thread. :meth:`close` disconnects.
    """

    def __init__(
        self,
        robot: RobotConfig | Mapping[str, Any] | None = None,
        *,
        node_ids: Sequence[int] = DEFAULT_NODE_IDS,
        eds_path: str | Path | None = None,
        plant: Any = None,
        q0: ArrayLike | None = None,
        units: DriveUnits | None = None,
        period_s: float = DEFAULT_PERIOD_S,
        ideal_latency: bool = False,
        wall_clock: bool = True,
    ) -> None:
        self.robot = as_robot_config(robot)
        node_ids = [int(n) for n in node_ids]
        if len(node_ids) != 3 or len(set(node_ids)) != 3:
            raise VirtualDriveError(f"need 3 distinct node IDs, got {node_ids}")
        self.units = units or DriveUnits.from_robot_config(self.robot)
        self.eds_path = Path(eds_path) if eds_path else default_eds_path()
        if not self.eds_path.is_file():
            raise VirtualDriveError(f"EDS file not found: {self.eds_path}")
        if not (math.isfinite(period_s) and period_s > 0):
            raise VirtualDriveError(f"period_s must be > 0, got {period_s}")
        # A drive's per mille are of its own 0x6076, an integer in mN*m (29 for 28.8).
        self.units = dataclasses.replace(
            self.units, rated_torque=round(self.units.rated_torque * 1000.0) / 1000.0)
        self.ideal_latency = bool(ideal_latency)
        #: A late SYNC steps the plant over the wall time that passed (True), or by one
        #: period whatever the delay (False: plant time = SYNC count, the realtime
        #: simulator's semantics, for drives hosted in the bridge's process).
        self.wall_clock = bool(wall_clock)
        self._lock = threading.RLock()
        self.drives = [
            VirtualDrive(n, self.eds_path, self.units, period_s, ideal_latency=ideal_latency,
                         lock=self._lock)
            for n in node_ids
        ]
        for drive in self.drives:
            self._set_identity_objects(drive)
            drive.on_change = self._on_drive_change
        self._heartbeat_subscribed: set[int] = set()
        self._monitor_stop = threading.Event()
        self._monitor: threading.Thread | None = None
        self._producer: threading.Thread | None = None
        self._producer_stop = threading.Event()
        self.sync_producer_node: int | None = None
        self.plant = plant if plant is not None else IndependentJointPlant.from_robot_config(
            self.robot
        )
        self.max_velocity = self.robot.joint_limits.max_velocity
        self.q0 = np.asarray(q0 if q0 is not None else default_q0(self.robot), dtype=float)
        self._share(self.plant.reset(self.q0))
        self.network: canopen.Network | None = None
        self._last_sync: float | None = None
        self.sync_count = 0
        self.skipped_periods = 0  # plant steps run for SYNCs that came late
        self.sync_times: list[float] = []  # perf_counter of each SYNC handled (last 60 s)
        self._max_sync_times = 60_000

    def _set_identity_objects(self, drive: VirtualDrive) -> None:
        """The drive settings a user checks on real hardware, from robot.yaml."""
        store = drive.node.sdo
        store[OD_RATED_TORQUE].raw = round(self.units.rated_torque * 1000.0)  # mN*m
        drive.max_torque = int(drive.node.object_dictionary[OD_MAX_TORQUE].default)
        store[OD_ENCODER_RESOLUTION][1].raw = int(self.units.counts_per_rev)
        store[OD_ENCODER_RESOLUTION][2].raw = 1
        ratio = self.units.gear_ratio
        if float(ratio).is_integer():
            store[OD_GEAR_RATIO][1].raw = int(ratio)
            store[OD_GEAR_RATIO][2].raw = 1
        else:
            store[OD_GEAR_RATIO][1].raw = round(ratio * 1000)
            store[OD_GEAR_RATIO][2].raw = 1000

    @property
    def node_ids(self) -> list[int]:
        return [d.node_id for d in self.drives]

    def drive(self, node_id: int) -> VirtualDrive:
        for d in self.drives:
            if d.node_id == node_id:
                return d
        raise VirtualDriveError(f"no simulated drive with node ID {node_id}")

    # ------------------------------------------------------------ bus
    def attach(self, bus: can.BusABC) -> VirtualDriveSet:
        """Use an open python-can bus (its notifier is started here)."""
        network = canopen.Network(bus)
        network.NOTIFIER_CYCLE = 0.05  # quick, clean shutdown of the receive thread
        for drive in self.drives:
            network.add_node(drive.node)
        network.subscribe(SYNC_COB_ID, self._on_sync)
        network.subscribe(NMT_COB_ID, self._on_nmt)
        network.connect()
        self.network = network
        self._monitor_stop.clear()
        self._monitor = threading.Thread(target=self._watch_heartbeats,
                                         name="drives_heartbeat_consumer", daemon=True)
        self._monitor.start()
        return self

    def connect(self, interface: str, channel: str, bitrate: int | None = None,
                **options: Any) -> VirtualDriveSet:
        """Open a python-can bus from interface arguments and :meth:`attach` to it."""
        kwargs = dict(options)
        if bitrate:
            kwargs["bitrate"] = int(bitrate)
        try:
            bus = can.Bus(interface=interface, channel=channel, **kwargs)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise VirtualDriveError(f"cannot open CAN bus {interface}:{channel}: {exc}") from None
        return self.attach(bus)

    def boot(self) -> None:
        """Power-up of every drive: boot-up message, then NMT PRE-OPERATIONAL."""
        for drive in self.drives:
            drive.node.nmt.send_command(0x81)  # INITIALISING: sends the boot-up message
            drive.node.nmt.send_command(0x80)  # PRE-OPERATIONAL
            drive.machine.apply_controlword(0)  # NOT READY TO SWITCH ON -> SWITCH ON DISABLED

    def reboot(self, node_id: int) -> None:
        """Power-cycle one drive: objects back to the EDS, boot-up message, PRE-OPERATIONAL."""
        drive = self.drive(node_id)
        drive.node.nmt.stop_heartbeat()
        if self.sync_producer_node == node_id:
            self._stop_sync_producer()
        drive.power_cycle()
        self._set_identity_objects(drive)
        with self._lock:
            self._share(self.plant.sample())
        drive.node.nmt.send_command(0x81)  # INITIALISING: the boot-up message
        drive.node.nmt.send_command(0x80)  # PRE-OPERATIONAL
        drive.machine.apply_controlword(0)  # NOT READY TO SWITCH ON -> SWITCH ON DISABLED
        logger.warning("drive %d: rebooted (configuration lost)", node_id)

    def close(self) -> None:
        self._monitor_stop.set()
        self._stop_sync_producer()
        if self._monitor is not None:
            self._monitor.join(timeout=2.0)
            self._monitor = None
        if self.network is not None:
            network, self.network = self.network, None
            for drive in self.drives:
                drive.node.nmt.stop_heartbeat()
            network.disconnect()

    # ------------------------------------------------------------ fail-safes, SYNC producer
    def _on_drive_change(self, drive: VirtualDrive, sync_cob_id: int | None = None) -> None:
        """0x1016 written: hear the producers; 0x1005 written: start / stop producing SYNC."""
        network = self.network
        if network is not None:
            for producer in drive.consumers:
                if producer not in self._heartbeat_subscribed:
                    self._heartbeat_subscribed.add(producer)
                    network.subscribe(HEARTBEAT_COB_BASE + producer, self._on_heartbeat)
        if sync_cob_id is None:
            return
        if sync_cob_id & SYNC_GENERATE_BIT:
            self._start_sync_producer(drive.node_id)
        elif self.sync_producer_node == drive.node_id:
            # The write comes from the producer thread's own network: stop it from outside.
            threading.Thread(target=self._stop_sync_producer, daemon=True).start()

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = time.monotonic()
        producer = can_id - HEARTBEAT_COB_BASE
        for drive in self.drives:
            drive.heartbeat_received(producer, now)

    def _watch_heartbeats(self) -> None:
        """The heartbeat consumer of every drive (CiA 301).

        Sleeps until the earliest deadline (last heartbeat + consumer time) of any watched
        producer, at most :data:`CONSUMER_IDLE_PERIOD_S`, so that it costs a wake-up per
        deadline, not one per millisecond; it checks at the deadline + at most
        :data:`CONSUMER_CHECK_PERIOD_S`.
        """
        timeout = CONSUMER_IDLE_PERIOD_S
        while not self._monitor_stop.wait(timeout):
            now = time.monotonic()
            deadlines = []
            for drive in self.drives:
                if not drive.consumers:
                    continue
                try:
                    drive.check_heartbeats(now)
                except Exception:  # keep watching the others
                    logger.exception("drive %d: heartbeat check failed", drive.node_id)
                deadlines += [last + time_s for time_s, last in drive.consumers.values()
                              if last is not None]
            timeout = CONSUMER_IDLE_PERIOD_S
            if deadlines:
                timeout = min(timeout, max(CONSUMER_CHECK_PERIOD_S,
                                           min(deadlines) - now + CONSUMER_CHECK_PERIOD_S))

    def _start_sync_producer(self, node_id: int) -> None:
        if self.sync_producer_node == node_id and self._producer is not None:
            return
        self._stop_sync_producer()
        self.sync_producer_node = node_id
        self._producer_stop.clear()
        self._producer = threading.Thread(target=self._produce_sync, args=(node_id,),
                                          name=f"drive{node_id}_sync_producer", daemon=True)
        self._producer.start()
        logger.info("drive %d: SYNC producer (0x1005 bit 30), period %g ms", node_id,
                    self.drive(node_id).cycle_period_s * 1e3)

    def _stop_sync_producer(self) -> None:
        producer, self._producer = self._producer, None
        self._producer_stop.set()
        if producer is not None and producer is not threading.current_thread():
            producer.join(timeout=2.0)
        self.sync_producer_node = None

    def _produce_sync(self, node_id: int) -> None:
        """The producer's timer: SYNC on the bus every 0x1006, and this set's own SYNC work.

        The producing drive handles its SYNC itself (a bus does not hand a node its own
        frames; udp_multicast's echo is ignored while producing, see :meth:`_on_sync`).
        """
        period_ns = round(self.drive(node_id).cycle_period_s * 1e9)
        next_ns = time.monotonic_ns()
        while not self._producer_stop.is_set():
            delay = next_ns - time.monotonic_ns()
            if delay > 0:
                time.sleep(delay / 1e9)
            now = time.monotonic_ns()
            if now - next_ns >= period_ns:  # late: skip the missed slots, no burst
                next_ns += (now - next_ns) // period_ns * period_ns
            network = self.network
            if network is None:
                return
            try:
                network.send_message(SYNC_COB_ID, b"")
            except (can.CanError, OSError) as exc:
                logger.warning("drive %d: SYNC send failed: %s", node_id, exc)
            self._handle_sync()
            next_ns += period_ns

    # ------------------------------------------------------------ cyclic
    def _share(self, sample: JointSample) -> None:
        counts = self.units.joint_to_counts(sample.q).tolist()
        velocity = self.units.joint_to_velocity(sample.qd).tolist()
        for j, drive in enumerate(self.drives):
            drive.set_sample(sample, int(counts[j]), int(velocity[j]))

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 2:
            return
        command, target = data[0], data[1]
        for drive in self.drives:
            if target not in (0, drive.node_id):
                continue
            if command in (0x81, 0x82):  # reset node / reset communication
                drive.node.nmt.send_command(0x81)
                drive.node.nmt.send_command(0x80)
                drive.pending = {}
            if drive.node.nmt.state == "OPERATIONAL" and drive.pdo_dirty:
                drive.reload_pdo_configuration()

    def _period(self) -> float:
        """The communication cycle period 0x1006 of the first drive (the plant's step)."""
        return self.drives[0].cycle_period_s

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """A SYNC from the bus (not while one of these drives produces it)."""
        if self.sync_producer_node is None:
            self._handle_sync()

    def _handle_sync(self) -> None:
        """One SYNC: physics over the elapsed cycle, latch sync RPDOs, send TPDOs."""
        now = time.perf_counter()
        with self._lock:
            self.sync_count += 1
            self.sync_times.append(now)
            if len(self.sync_times) > self._max_sync_times:
                del self.sync_times[: self._max_sync_times // 2]
            if self._last_sync is not None:
                self._advance_plant(now - self._last_sync)
            self._last_sync = now
            operational = [d.node.nmt.state == "OPERATIONAL" for d in self.drives]
            for drive, is_op in zip(self.drives, operational, strict=True):
                if is_op:
                    drive.on_sync()
                else:
                    drive.applied_torque = 0
                drive.start_interval(now)
            for drive, is_op in zip(self.drives, operational, strict=True):
                if is_op:
                    drive.transmit_tpdos()

    def _advance_plant(self, elapsed_s: float) -> None:
        """Step the plant over the time since the last SYNC, under the torque each drive
        applied during it.

        One plant step per SYNC in stepped tests (``ideal_latency``) and with ``wall_clock``
        off; else as many steps as periods have passed (at most
        :data:`MAX_CATCH_UP_STEPS`): a late SYNC means the drives held their torque that
        long, as real drives would. The torque of each step is the time-weighted mean of
        what the drives applied during it (wall-clock arrival times, unless
        ``ideal_latency``).
        """
        period = self._period()
        steps = 1 if self.ideal_latency or not self.wall_clock else int(
            min(MAX_CATCH_UP_STEPS, max(1, round(elapsed_s / period))))
        sample = None
        for i in range(steps):
            start, end = i * period, (elapsed_s if i == steps - 1 else (i + 1) * period)
            torque_permille = np.array([d.interval_torque(start, end) for d in self.drives])
            if getattr(self.plant, "takes_command_torque", False):
                tau_joint = self.units.permille_to_drive_torque(torque_permille)
            else:
                tau_joint = self.units.permille_to_output_torque(torque_permille)
            sample = self.plant.step(tau_joint, period)
        assert sample is not None
        self.skipped_periods += steps - 1
        self._share(sample)
        fast = np.abs(sample.qd) > self.max_velocity
        for j in np.flatnonzero(fast):
            drive = self.drives[int(j)]
            if drive.machine.state != FAULT:
                drive.fault(EMCY_SPEED, send_emcy=True)

    # ------------------------------------------------------------ test hooks
    def inject_fault(self, node_id: int, code: int = EMCY_OVERCURRENT,
                     send_emcy: bool = False) -> None:
        """Put one drive in FAULT (statusword fault bit); optionally send its EMCY."""
        with self._lock:
            self.drive(node_id).fault(code, send_emcy)

    def send_emcy(self, node_id: int, code: int = EMCY_GENERIC, register: int = 0x01) -> None:
        """Send an EMCY message from one drive without changing its state."""
        self.drive(node_id).node.emcy.send(code, register)

    def mute(self, node_id: int, muted: bool = True) -> None:
        """Stop (or resume) one drive's TPDOs, as a broken cable would."""
        self.drive(node_id).muted = muted

    def states(self) -> dict[int, str]:
        return {d.node_id: d.machine.state for d in self.drives}

    def joint_sample(self) -> JointSample:
        return self.drives[0].sample

    def sync_statistics(self, window: int = 5000) -> dict[str, float]:
        """Mean period, its standard deviation and the worst deviation of the last SYNCs."""
        with self._lock:
            times = self.sync_times[-window:]
        if len(times) < 3:
            return {"count": float(len(times))}
        periods = np.diff(times)
        nominal = self._period()
        return {
            "count": float(len(times)),
            "rate_hz": 1.0 / float(np.mean(periods)),
            "period_mean_ms": float(np.mean(periods)) * 1e3,
            "period_std_ms": float(np.std(periods)) * 1e3,
            "max_abs_deviation_ms": float(np.max(np.abs(periods - nominal))) * 1e3,
            "p99_abs_deviation_ms": float(np.percentile(np.abs(periods - nominal), 99)) * 1e3,
        }


def default_q0(robot: RobotConfig) -> np.ndarray:
    """Joint angles at the first waypoint of the path (what every run starts from)."""
    from delta_traj.kinematics import DeltaGeometry
    from delta_traj.trajectory import path_start_joints

    return np.asarray(path_start_joints(DeltaGeometry.from_config(robot), load_scenarios()),
                      dtype=float)


def _build_parser() -> argparse.ArgumentParser:
    from can.interfaces.udp_multicast import UdpMulticastBus

    parser = argparse.ArgumentParser(
        prog="delta_virtual_drives",
        description="Three simulated CiA 402 torque drives on a python-can bus.",
    )
    parser.add_argument("--interface", default="udp_multicast",
                        help="python-can interface (default udp_multicast)")
    parser.add_argument("--channel", default=UdpMulticastBus.DEFAULT_GROUP_IPv6,
                        help="python-can channel (default: udp_multicast IPv6 group)")
    parser.add_argument("--bitrate", type=int, default=0, help="bit/s (0 = interface default)")
    parser.add_argument("--bus-option", action="append", default=[], metavar="KEY=VALUE",
                        help="extra python-can bus argument, e.g. port=43114 (repeatable)")
    parser.add_argument("--node-ids", type=int, nargs=3, default=list(DEFAULT_NODE_IDS))
    parser.add_argument("--eds", default="", help="EDS file (default: the shipped one)")
    parser.add_argument("--plant", choices=("independent", "pybullet"), default="independent")
    parser.add_argument("--q0", type=float, nargs=3, default=None,
                        help="initial joint angles, rad (default: IK of the path start)")
    parser.add_argument("--robot-config", default="", help="robot.yaml (default: shipped)")
    parser.add_argument("--duration", type=float, default=0.0,
                        help="seconds to run, 0 = until SIGINT/SIGTERM")
    parser.add_argument("--stats-period", type=float, default=0.0,
                        help="print SYNC rate statistics every N seconds (0 = at exit only)")
    parser.add_argument("--log-level", default="INFO")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``delta_virtual_drives``."""
    args = _build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(),
                        format="[%(levelname)s] [%(name)s]: %(message)s")
    logging.getLogger("canopen").setLevel(logging.WARNING)
    try:
        robot = load_robot_config(args.robot_config or None)
        plant = PyBulletPlantAdapter(robot) if args.plant == "pybullet" else None
        drives = VirtualDriveSet(robot, node_ids=args.node_ids, eds_path=args.eds or None,
                                 plant=plant, q0=args.q0)
        drives.connect(args.interface, args.channel, args.bitrate or None,
                       **parse_bus_options(args.bus_option))
    except (ConfigError, VirtualDriveError) as exc:
        print(f"delta_virtual_drives: {exc}", file=sys.stderr)
        return 2
    sys.setswitchinterval(0.0002)  # the receive thread must not wait 5 ms for the GIL
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    drives.boot()
    logger.info("drives %s on %s:%s, plant %s, q0 %s", drives.node_ids, args.interface,
                args.channel, args.plant, np.round(drives.q0, 4).tolist())
    started = time.monotonic()
    try:
        while not stop.is_set():
            timeout = args.stats_period if args.stats_period > 0 else 0.5
            if args.duration > 0:
                timeout = min(timeout, max(0.0, started + args.duration - time.monotonic()))
            stop.wait(timeout)
            if args.stats_period > 0:
                logger.info("SYNC %s", _format_stats(drives.sync_statistics()))
            if args.duration > 0 and time.monotonic() - started >= args.duration:
                break
    finally:
        logger.info("SYNC total %d; %s", drives.sync_count,
                    _format_stats(drives.sync_statistics()))
        drives.close()
    return 0


def _format_stats(stats: dict[str, float]) -> str:
    return ", ".join(
        f"{k} {v:.4g}" if not math.isnan(v) else f"{k} nan" for k, v in stats.items()
    )


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


__all__ = [
    "VirtualDrive",
    "VirtualDriveError",
    "VirtualDriveSet",
    "default_eds_path",
    "default_q0",
    "main",
    "parse_bus_options",
]
