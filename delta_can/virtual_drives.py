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

from delta_can.bridge import default_eds_path, parse_bus_options, pdo_struct
from delta_can.drive_model import (
    FAULT,
    MODE_CYCLIC_SYNCHRONOUS_TORQUE,
    Cia402StateMachine,
    IndependentJointPlant,
    JointSample,
    PyBulletPlantAdapter,
)
from delta_can.units import INT16_MAX, DriveUnits
from delta_common.config import ConfigError
from delta_common.robot_config import RobotConfig, as_robot_config, load_robot_config

logger = logging.getLogger("delta_can.virtual_drives")

SYNC_COB_ID = 0x80
NMT_COB_ID = 0x000
#: EMCY error codes (CiA 301 / CiA 402).
EMCY_GENERIC = 0x1000
EMCY_OVERCURRENT = 0x2310
EMCY_SPEED = 0x8400
#: Default drive node IDs.
DEFAULT_NODE_IDS = (1, 2, 3)
DEFAULT_PERIOD_S = 0.001

# Object indices used by the drive firmware.
OD_ERROR_REGISTER = 0x1001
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
OD_TORQUE_DEMAND = 0x6074
OD_RATED_TORQUE = 0x6076
OD_TORQUE_ACTUAL = 0x6077
OD_ENCODER_RESOLUTION = 0x608F
OD_GEAR_RATIO = 0x6091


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
        self.node.add_read_callback(self._on_sdo_read)
        self.node.add_write_callback(self._on_sdo_write)
        for pdo_map in self.node.rpdo.map.values():
            pdo_map.add_callback(self._on_rpdo)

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
        if index == OD_CYCLE_PERIOD:
            period_us = int(od.decode_raw(data))
            self.cycle_period_s = period_us / 1e6 if period_us > 0 else self.default_period_s
            return
        if index in (OD_CONTROLWORD, OD_MODE, OD_TARGET_TORQUE, OD_MAX_TORQUE):
            with self.lock:
                self._apply(index, od.decode_raw(data))
                self._update_applied()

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

    def interval_torque(self, elapsed_s: float) -> float:
        """Mean applied torque (per mille) since the last SYNC, ``elapsed_s`` long.

        With ``ideal_latency`` (stepped tests) a command that arrived during the interval
        counts for all of it: the zero-delay semantics of the lockstep simulator.
        """
        if self.ideal_latency or elapsed_s <= 0.0 or len(self._segments) == 1:
            return float(self.applied_torque)
        total = 0.0
        for (t0, value), (t1, _) in zip(self._segments, [*self._segments[1:], (elapsed_s, 0)],
                                        strict=True):
            lo, hi = min(max(t0, 0.0), elapsed_s), min(max(t1, 0.0), elapsed_s)
            total += value * (hi - lo)
        return total / elapsed_s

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
        self._lock = threading.RLock()
        self.drives = [
            VirtualDrive(n, self.eds_path, self.units, period_s, ideal_latency=ideal_latency,
                         lock=self._lock)
            for n in node_ids
        ]
        for drive in self.drives:
            self._set_identity_objects(drive)
        self.plant = plant if plant is not None else IndependentJointPlant.from_robot_config(
            self.robot
        )
        self.max_velocity = self.robot.joint_limits.max_velocity
        self.q0 = np.asarray(q0 if q0 is not None else default_q0(self.robot), dtype=float)
        self._share(self.plant.reset(self.q0))
        self.network: canopen.Network | None = None
        self._last_sync: float | None = None
        self.sync_count = 0
        self.sync_times: list[float] = []  # perf_counter of each SYNC handled (last 60 s)
        self._max_sync_times = 60_000

    def _set_identity_objects(self, drive: VirtualDrive) -> None:
        """The drive settings a user checks on real hardware, from robot.yaml."""
        store = drive.node.sdo
        store[OD_RATED_TORQUE].raw = round(self.units.rated_torque * 1000.0)  # mN*m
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

    def close(self) -> None:
        if self.network is not None:
            network, self.network = self.network, None
            for drive in self.drives:
                drive.node.nmt.stop_heartbeat()
            network.disconnect()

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
        """Step the plant by one cycle under the torque each drive applied during it."""
        torque_permille = np.array([d.interval_torque(elapsed_s) for d in self.drives])
        if getattr(self.plant, "takes_command_torque", False):
            tau_joint = self.units.motor_to_plant_command(torque_permille)
        else:
            tau_joint = self.units.permille_to_output_torque(torque_permille)
        sample = self.plant.step(tau_joint, self._period())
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
    """Joint angles at the first waypoint of the path (what every run starts from).

    Falls back to the middle of the joint range when the kinematics or the path
    cannot be loaded.
    """
    try:
        from delta_common.config import load_scenarios
        from delta_traj.kinematics import DeltaGeometry, inverse

        scenarios = load_scenarios()
        path = scenarios["path"]
        first = path["sequence"][0]
        geometry = DeltaGeometry.from_config(robot)
        return np.asarray(inverse(geometry, np.asarray(path[f"point_{first}"], float)), float)
    except Exception as exc:  # any failure falls back, with a log line
        middle = 0.5 * (robot.joint_limits.lower + robot.joint_limits.upper)
        logger.warning("q0 from the path start failed (%s); using %.3f rad", exc, middle)
        return np.full(3, middle)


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
