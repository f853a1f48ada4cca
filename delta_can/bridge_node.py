"""``delta_can_bridge``: the CANopen drive bridge as a ROS 2 node, a drop-in for the simulator.

A thin shell around :class:`delta_can.bridge.DriveBridge` (all CAN, CiA 402 and safety
logic lives there, ROS-free):

* publishes ``/joint_states`` (``sensor_msgs/JointState``, ``joint_1..3``, position rad,
  velocity rad/s, effort = applied joint torque N*m), one message per SYNC sample, from
  the CAN receive thread as soon as the three drives' TPDOs are in, stamped like the
  simulator's samples: plant time ``k * sync_period`` (delta_common.timebase), k the SYNC
  slot since start on the wall clock, so the trajectory and controller nodes pair
  states and references by stamp exactly as with the simulator;
* takes ``/effort_command`` (``sensor_msgs/JointState``, names ``joint_1..3``, efforts),
  decoded and checked by the simulator's codec (:func:`delta_common.messages.effort_command_codec`):
  each valid command goes to the drives (asynchronous RPDO by default: at once); invalid
  ones (wrong names or length, non-finite efforts) are counted as ``rejected messages``;
* realtime timing contract: SYNC at 1 kHz on the wall clock (the bridge thread), the
  controller answers each state as it comes; a command missing for longer than
  ``command_watchdog`` trips the bridge;
* ``/diagnostics`` (``diagnostic_msgs/DiagnosticArray``) every ``diagnostics_period`` and at
  once on a trip: the loop status (rate, jitter, latency state stamp -> command arrival,
  counters, bridge state, trip reason; ERROR while tripped; latency = command arrival -
  SYNC of the sample it answers) and one status per drive (CiA
  402 state, statusword, NMT state, torques, TPDO age, EMCY);
* service ``~/reset`` (``std_srvs/srv/Trigger``): clears a trip (drive fault reset, back to
  OPERATION ENABLED); answers once the bridge runs again, or why not.

Parameters: :data:`BRIDGE_PARAMS` (config/can_bridge.yaml has them all, commented).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

from can.interfaces.udp_multicast import UdpMulticastBus
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from delta_can.bridge import (
    BridgeError,
    BridgeState,
    BridgeStatus,
    DriveBridge,
    DriveNotRespondingError,
    JointFeedback,
    TripReason,
    config_from_mapping,
    units_from_mapping,
)
from delta_common import qos
from delta_common.config import ConfigError
from delta_common.diagnostics import (
    LEVEL_ERROR,
    LEVEL_OK,
    LEVEL_WARN,
    REJECTED,
    WATCHDOG_TRIPS,
    LoopDiagnostics,
)
from delta_common.fast_loop import FastLoop
from delta_common.messages import effort_command_codec, joint_states_codec
from delta_common.node_main import RosSession, run_node
from delta_common.robot_config import load_robot_config
from delta_common.ros_params import ParameterValidationError, ParamKind, ParamSpec
from delta_common.stop import STOP

NODE_NAME = "delta_can_bridge"
EXIT_BRIDGE_FAILED = 1


def _rpdo_type_problem(value: int) -> str | None:
    if 1 <= value <= 240 or value in (254, 255):
        return None
    return f"transmission type {value} is not 1..240 (synchronous) or 254/255 (asynchronous)"


def _direction_problem(values: list[float]) -> str | None:
    if all(v in (-1.0, 1.0) for v in values):
        return None
    return f"direction entries must be +1 or -1, got {values}"


BRIDGE_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("interface", "udp_multicast", "python-can interface (socketcan, pcan, kvaser, "
              "virtual, udp_multicast, ...)", read_only=True),
    ParamSpec("channel", UdpMulticastBus.DEFAULT_GROUP_IPv6, "python-can channel (can0, "
              "PCAN_USBBUS1, a multicast group, ...)", read_only=True),
    ParamSpec("bitrate", 1_000_000, "CAN bit rate, 0 = leave the interface's setting",
              range=(0, 8_000_000), unit="bit/s", read_only=True),
    ParamSpec("bus_options", [""], "extra python-can bus arguments as key=value strings "
              "(e.g. port=43114); empty strings are ignored", kind=ParamKind.STR_ARRAY,
              read_only=True),
    ParamSpec("node_ids", [1, 2, 3], "CANopen node IDs of the drives of joint_1..3",
              length=3, range=(1, 127), read_only=True),
    ParamSpec("eds_file", "", "object dictionary of the drives ('' = the shipped "
              "config/can/delta_drive.eds)", read_only=True),
    ParamSpec("robot_config", "", "robot.yaml ('' = the shipped config)", read_only=True),
    ParamSpec("sync_period", 0.001, "SYNC period = control period", range=(1e-4, 0.1),
              unit="s", read_only=True),
    ParamSpec("tpdo_timeout", 0.010, "trip when a drive's TPDOs are missing this long",
              range=(1e-4, 10.0), unit="s", read_only=True),
    ParamSpec("command_watchdog", 0.005, "trip when no /effort_command came this long "
              "(armed by the first command)", range=(1e-4, 10.0), unit="s", read_only=True),
    ParamSpec("enable_timeout", 2.0, "trip when the drives are not in OPERATION ENABLED "
              "this long after start or reset", range=(0.01, 60.0), unit="s", read_only=True),
    ParamSpec("startup_timeout", 10.0, "keep trying to configure the drives (SDO) this "
              "long at start", range=(0.0, 600.0), unit="s", read_only=True),
    ParamSpec("fault_reaction", "quick_stop", "what a trip does to every drive",
              choices=("quick_stop", "zero_torque"), read_only=True),
    ParamSpec("rpdo_transmission_type", 255, "RPDO1 transmission type: 255/254 = applied "
              "on arrival (sent at once per command), 1 = applied at the next SYNC",
              range=(1, 255), check=_rpdo_type_problem, read_only=True),
    ParamSpec("pdo_layout", "full", "TPDOs: full = TPDO1 statusword+position+mode, TPDO2 "
              "velocity+torque (106 % of 1 Mbit/s at 1 kHz); compact = one 8-byte TPDO, "
              "velocity from positions (75 %)", choices=("full", "compact"), read_only=True),
    ParamSpec("sdo_timeout", 0.3, "SDO response timeout", range=(0.01, 10.0), unit="s",
              read_only=True),
    ParamSpec("verify_drive_settings", "error", "compare 0x6076/0x608F/0x6091 with "
              "robot.yaml at start", choices=("error", "warn", "off"), read_only=True),
    ParamSpec("heartbeat_ms", 0, "0x1017 producer heartbeat written to the drives, 0 = "
              "leave", range=(0, 65535), unit="ms", read_only=True),
    ParamSpec("realtime_priority", 0, "SCHED_FIFO priority of the SYNC thread, 0 = normal",
              range=(0, 99), read_only=True),
    ParamSpec("compensate_gear_efficiency", False, "divide commands by gear.efficiency "
              "(default: the simulator's nominal conversion)", read_only=True),
    ParamSpec("max_torque_permille", -1, "torque clamp and 0x6072, per mille of rated "
              "motor torque; -1 = peak current * K_t from robot.yaml",
              range=(-1, 32767), read_only=True),
    ParamSpec("velocity_units_per_count_s", 1.0, "0x606C velocity units per motor "
              "count/s", range=(1e-9, 1e9), read_only=True),
    ParamSpec("position_offset", [0.0, 0.0, 0.0], "joint angle at encoder count 0",
              length=3, range=(-10.0, 10.0), unit="rad", read_only=True),
    ParamSpec("direction", [1.0, 1.0, 1.0], "+1 or -1: sign of motor counts / torque per "
              "joint", length=3, check=_direction_problem, read_only=True),
    ParamSpec("diagnostics_period", 1.0, "period of the /diagnostics report",
              range=(0.05, 60.0), unit="s", read_only=True),
    qos.QOS_DEPTH_PARAM,
)

_COUNTERS = (REJECTED, WATCHDOG_TRIPS)


class _RosLogHandler(logging.Handler):
    """Forwards the ``delta_can`` Python log records to the node's ROS logger."""

    def __init__(self, ros_logger: Any) -> None:
        super().__init__(level=logging.INFO)
        self.ros_logger = ros_logger

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = record.getMessage()
            if record.levelno >= logging.ERROR:
                self.ros_logger.error(text)
            elif record.levelno >= logging.WARNING:
                self.ros_logger.warning(text)
            else:
                self.ros_logger.info(text)
        except Exception:  # logging must never break the bridge
            self.handleError(record)


def _parameter_mapping(values: Any) -> dict[str, Any]:
    mapping = dict(values)
    mapping["bus_options"] = [s for s in mapping.get("bus_options", []) if str(s).strip()]
    return mapping


class BridgeNode:
    """The ROS side of the bridge (module docstring); runs in :func:`_run`."""

    def __init__(self, node: Any, params: Any) -> None:
        self.node = node
        self.log = node.get_logger()
        for name, level in (("delta_can", logging.INFO), ("canopen", logging.WARNING),
                            ("can", logging.WARNING)):
            library_logger = logging.getLogger(name)
            library_logger.setLevel(level)
            library_logger.propagate = False
            library_logger.addHandler(_RosLogHandler(self.log))
        mapping = _parameter_mapping(params)
        try:
            robot = load_robot_config(params.robot_config or None)
            self.units = units_from_mapping(robot, mapping)
            self.config = config_from_mapping(mapping)
        except (ConfigError, ValueError) as exc:
            raise ParameterValidationError(str(exc)) from None
        self.startup_timeout_s = float(params.startup_timeout)
        self.bridge = DriveBridge(self.config, self.units)
        depth = int(params.qos_depth)
        self.joint_pub = node.create_publisher(JointState, qos.JOINT_STATES,
                                               qos.data_qos(depth))
        self.diag_pub = node.create_publisher(DiagnosticArray, qos.DIAGNOSTICS,
                                              qos.diagnostics_qos())
        self.state_layout = joint_states_codec().layout  # packed in the CAN receive thread
        self.command_codec = effort_command_codec()
        self._diag_lock = threading.Lock()
        period = self.config.sync_period_ns / 1e9
        self.diag = LoopDiagnostics(
            node, status_name=f"{NODE_NAME}: loop", hardware_id=self.config.channel,
            publish_period_s=1e9, nominal_period_s=period, min_rate_hz=0.9 / period,
            counters=_COUNTERS, warn_counters=(WATCHDOG_TRIPS,), publisher=self.diag_pub,
        )
        self.node_rejected = 0
        self.bridge.add_feedback_callback(self._on_feedback)
        self.bridge.add_trip_callback(self._on_trip)
        self.reset_service = node.create_service(Trigger, "~/reset", self._on_reset)
        self.diag_timer = node.create_timer(float(params.diagnostics_period),
                                            self.publish_diagnostics)

    # ------------------------------------------------------------------ start / stop
    def start(self) -> None:
        """Open the bus, configure the drives (retrying up to startup_timeout), start SYNC."""
        self.bridge.connect()
        deadline = time.monotonic() + self.startup_timeout_s
        while True:
            try:
                self.bridge.configure()
                break
            except DriveNotRespondingError as exc:
                if time.monotonic() >= deadline:
                    raise
                self.log.warning(f"drives not answering yet ({exc}); retrying",
                                 throttle_duration_sec=2.0)
                time.sleep(0.5)
        self.log.info(
            f"drives {list(self.config.node_ids)} configured on {self.config.interface}:"
            f"{self.config.channel}; units {self.units.describe()}"
        )
        self.bridge.start_realtime()

    def close(self) -> None:
        self.bridge.close()

    # ------------------------------------------------------------------ data path
    def _on_feedback(self, feedback: JointFeedback) -> None:
        """One SYNC sample: publish it (CAN receive thread)."""
        if STOP.requested or not self.node.context.ok():
            return  # stopping: the ROS context may already be shut down
        values = [*feedback.position.tolist(), *feedback.velocity.tolist(),
                  *feedback.effort.tolist()]
        self.joint_pub.publish(self.state_layout.pack(values, feedback.stamp_ns))
        with self._diag_lock:
            self.diag.tick()

    def on_command(self, raw: bytes) -> None:
        """One serialized /effort_command (main loop thread), checked as the simulator does."""
        stamp, effort, reason = self.command_codec.decode(raw)
        if reason is not None:
            self.node_rejected += 1
            self.log.warning(f"/effort_command rejected: {reason}", throttle_duration_sec=1.0)
            return
        accepted = self.bridge.set_command(effort, stamp)
        latency = self.bridge.last_command_latency_ns
        if accepted and latency is not None:
            with self._diag_lock:
                self.diag.latency_ns(latency)

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        status = self.bridge.status()
        if status.state is not BridgeState.TRIPPED:
            response.success = status.state is BridgeState.RUNNING
            response.message = f"not tripped (bridge {status.state.value})"
            return response
        self.log.info(f"reset requested (trip: {status.trip.message if status.trip else '?'})")
        self.bridge.request_reset()
        timeout = self.config.enable_timeout_ns / 1e9 + 0.5
        running = self.bridge.wait_for_state(BridgeState.RUNNING, timeout)
        status = self.bridge.status()
        response.success = bool(running)
        if running:
            response.message = "drives in OPERATION ENABLED; the watchdog re-arms with the " \
                               "next command"
        else:
            reason = status.trip.message if status.trip else status.state.value
            response.message = f"reset failed: {reason}"
        self.publish_diagnostics()
        return response

    def _on_trip(self, reason: TripReason) -> None:
        if STOP.requested or not self.node.context.ok():
            return
        # The core has logged the reason (forwarded to this node's log); say how to go on.
        self.log.error(f"bridge tripped ({reason.kind}); call ~/reset to run again")
        self.publish_diagnostics()

    # ------------------------------------------------------------------ diagnostics
    def build_diagnostics(self) -> DiagnosticArray:
        status = self.bridge.status()
        with self._diag_lock:
            diag = self.diag
            diag.counters[REJECTED] = self.node_rejected + status.commands_rejected
            diag.counters[WATCHDOG_TRIPS] = status.watchdog_trips
            _loop_values(diag, status)
            level, message = _bridge_level(status)
            diag.set_status(level, message)
            report = diag.build()
        report.status.extend(_drive_status(d, self.config.channel) for d in status.drives)
        return report

    def publish_diagnostics(self) -> None:
        if STOP.requested or not self.node.context.ok():
            return
        self.diag_pub.publish(self.build_diagnostics())


def _bridge_level(status: BridgeStatus) -> tuple[int, str]:
    if status.state is BridgeState.TRIPPED:
        trip = status.trip
        text = f"TRIPPED ({trip.kind}): {trip.message}" if trip else "TRIPPED"
        return LEVEL_ERROR, text + "; call ~/reset"
    if status.state is BridgeState.RUNNING:
        return LEVEL_OK, "running"
    return LEVEL_WARN, status.state.value


def _loop_values(diag: LoopDiagnostics, status: BridgeStatus) -> None:
    trip = status.last_trip
    values = {
        "bridge state": status.state.value,
        "trip reason": (f"{status.trip.kind}: {status.trip.message}" if status.trip else ""),
        "last trip": (f"{trip.kind}: {trip.message}" if trip else ""),
        "trips": status.trips,
        "SYNC rate [Hz]": f"{status.sync_rate_hz:.1f}",
        "SYNC period std [us]": f"{status.sync_period_std_us:.1f}",
        "SYNC max deviation [us]": f"{status.sync_max_deviation_us:.1f}",
        "SYNC to sample p50 [us]": f"{status.feedback_latency_p50_us:.0f}",
        "SYNC to sample p99 [us]": f"{status.feedback_latency_p99_us:.0f}",
        "estimated bus load [%]": f"{100 * status.bus_load:.0f}",
        "overruns (late cycles)": status.overruns,
        "cycles": status.cycles,
        "samples published": status.feedback_count,
        "incomplete cycles": status.incomplete_cycles,
        "commands accepted": status.commands_accepted,
        "commands non-finite": status.commands_rejected,
        "commands clamped": status.commands_clamped,
        "commands while tripped": status.commands_ignored_tripped,
        "CAN send errors": status.send_errors,
    }
    for key, value in values.items():
        diag.set_value(key, value)


def _drive_status(drive: Any, channel: str) -> DiagnosticStatus:
    status = DiagnosticStatus()
    status.name = f"{NODE_NAME}: drive joint_{drive.joint} (node {drive.node_id})"
    status.hardware_id = f"{channel}/node{drive.node_id}"
    if drive.state == "FAULT" or drive.state == "FAULT REACTION ACTIVE":
        status.level = LEVEL_ERROR
    elif drive.state == "OPERATION ENABLED":
        status.level = LEVEL_OK
    else:
        status.level = LEVEL_WARN
    status.message = drive.state
    pairs = [
        ("CiA 402 state", drive.state),
        ("statusword", f"0x{drive.statusword:04X}"),
        ("controlword", f"0x{drive.controlword:04X}"),
        ("NMT state", drive.nmt_state),
        ("target torque [permille]", str(drive.target_torque_permille)),
        ("torque actual [permille]", str(drive.torque_actual_permille)),
        ("TPDOs received", str(drive.tpdo_count)),
        ("TPDO age [ms]", f"{drive.tpdo_age_ns / 1e6:.1f}"),
        ("EMCY count", str(drive.emcy_count)),
        ("last EMCY", drive.last_emcy),
    ]
    status.values = [KeyValue(key=k, value=v) for k, v in pairs]
    return status


def _run(session: RosSession) -> int | None:
    from delta_common.ros_params import declare_parameters

    node = session.create_node(NODE_NAME)
    params = declare_parameters(node, BRIDGE_PARAMS)
    bridge_node = BridgeNode(node, params)
    session.on_close(bridge_node.close)
    try:
        bridge_node.start()
    except (BridgeError, ConfigError) as exc:
        node.get_logger().error(f"bridge did not start: {exc}")
        return EXIT_BRIDGE_FAILED
    loop = FastLoop(node)
    commands = loop.create_subscription(JointState, qos.EFFORT_COMMAND,
                                        qos.data_qos(int(params.qos_depth)), raw=True)
    session.on_close(loop.close)
    while True:
        if loop.wait(0.1):
            while (msg := loop.take(commands)) is not None:
                bridge_node.on_command(msg)


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``delta_can_bridge``."""
    return run_node(NODE_NAME, _run, argv)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
