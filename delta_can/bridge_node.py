"""``delta_can_bridge``: the CANopen drive bridge as a ROS 2 node, a drop-in for the simulator.

A thin shell around :class:`delta_can.bridge.DriveBridge` (all CAN, CiA 402 and safety
logic lives there, ROS-free):

* publishes ``/joint_states`` (``sensor_msgs/JointState``, ``joint_1..3``, position rad,
  velocity rad/s, effort = the drive torque at the joint before the gear's losses, N*m,
  as the simulator), one message per SYNC sample while the bridge runs (not during the
  soft start), from the CAN receive thread, stamped like the simulator's samples: plant
  time ``k * sync_period`` (delta_common.timebase), k the SYNC slot since start on the
  wall clock, so the trajectory and controller nodes pair states and references by stamp
  exactly as with the simulator;
* takes ``/effort_command`` (``sensor_msgs/JointState``, names ``joint_1..3``, efforts),
  decoded and checked by the simulator's codec (:func:`delta_common.messages.effort_command_codec`):
  invalid ones (wrong names or length, non-finite efforts) are counted as ``rejected
  messages``;
* ``/diagnostics`` every ``diagnostics_period``, at once on a trip and on the outcome of a
  stop: the loop (rate, jitter, latency, counters, bridge state, trip reason, stop
  outcome, bus errors, I2t) and one status per drive (CiA 402 state, statusword, NMT
  state, torques, TPDO age, EMCY, 0x603F error code, identity);
* service ``~/reset`` (``std_srvs/srv/Trigger``): clears a trip (reconfigures drives that
  rebooted, fault reset, back to OPERATION ENABLED); answers once running, or why not;
* SIGINT / SIGTERM: quick stop, statuswords read back by SDO, NMT pre-operational; the
  outcome in the log and on ``/diagnostics``;
* ``bringup:=true``: the bring-up procedure (:mod:`delta_can.bringup`) instead of
  tracking, its report in the log, then exit;
* ``virtual_drives:=true`` (tests and demos only): three simulated drives hosted in this
  process on the python-can ``virtual`` bus (``virtual_plant``: PyBullet or the
  independent-joint model).

Parameters: the fields of :class:`delta_can.config.BridgeConfig`, defaults from
config/can_bridge.yaml; config/can_bridge_hardware.yaml for real drives.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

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
    StopOutcome,
    TripReason,
)
from delta_can.config import NODE_NAME, BridgeConfig, bridge_param_specs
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
from delta_common.realtime import apply_realtime_priority
from delta_common.robot_config import load_robot_config
from delta_common.ros_params import ParameterValidationError, ParamSpec
from delta_common.stop import STOP

EXIT_BRIDGE_FAILED = 1
_COUNTERS = (REJECTED, WATCHDOG_TRIPS)


def node_param_specs() -> tuple[ParamSpec, ...]:
    """The node's parameter table: generated from BridgeConfig, plus the QoS depth."""
    return (*bridge_param_specs(), qos.QOS_DEPTH_PARAM)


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
        try:
            self.config = BridgeConfig.from_mapping(dict(params))
            self.robot = load_robot_config(self.config.robot_config or None)
            self.bridge = DriveBridge(self.config, self.robot)
        except (ConfigError, ValueError) as exc:
            raise ParameterValidationError(str(exc)) from None
        self.drives: Any = None
        depth = int(params.qos_depth)
        self.joint_pub = node.create_publisher(JointState, qos.JOINT_STATES,
                                               qos.data_qos(depth))
        self.diag_pub = node.create_publisher(DiagnosticArray, qos.DIAGNOSTICS,
                                              qos.diagnostics_qos())
        self.state_layout = joint_states_codec().layout  # packed in the CAN receive thread
        self.command_codec = effort_command_codec()
        self._diag_lock = threading.Lock()
        period = self.config.sync_period
        self.diag = LoopDiagnostics(
            node, status_name=f"{NODE_NAME}: loop", hardware_id=self.config.channel,
            publish_period_s=1e9, nominal_period_s=period, min_rate_hz=0.9 / period,
            counters=_COUNTERS, warn_counters=(WATCHDOG_TRIPS,), publisher=self.diag_pub,
        )
        self.node_rejected = 0
        self.bridge.add_feedback_callback(self._on_feedback)
        self.bridge.add_trip_callback(self._on_trip)
        self.bridge.add_stop_callback(self._on_stop)
        self.reset_service = node.create_service(Trigger, "~/reset", self._on_reset)
        self.diag_timer = node.create_timer(self.config.diagnostics_period,
                                            self.publish_diagnostics)

    # ------------------------------------------------------------------ start / stop
    def start_virtual_drives(self) -> None:
        """``virtual_drives``: the simulated drives in this process, on the virtual bus."""
        from delta_can.drive_model import PyBulletPlantAdapter
        from delta_can.virtual_drives import VirtualDriveSet

        config = self.config
        plant = PyBulletPlantAdapter(self.robot) if config.virtual_plant == "pybullet" else None
        q0 = None if config.virtual_q0_path_start else list(config.virtual_q0)
        # The realtime simulator's timing, over real CAN frames: the plant steps once per
        # SYNC (plant time = SYNC count; the bridge stamps the same way), under the command
        # that reached the drives before that SYNC (ideal_latency). On a loaded machine a
        # late SYNC slows simulated time instead of moving the arms under a held torque.
        self.drives = VirtualDriveSet(self.robot, node_ids=config.node_ids,
                                      eds_path=config.eds_file or None, plant=plant, q0=q0,
                                      period_s=config.sync_period, wall_clock=False,
                                      ideal_latency=True)
        self.drives.connect("virtual", config.channel)
        self.drives.boot()
        self.log.info(f"virtual_drives: three simulated drives ({config.virtual_plant} plant)"
                      f" on the virtual bus '{config.channel}' in this process")

    def start(self, startup_timeout_s: float, commands: Any = None, loop: Any = None) -> None:
        """Open the bus, configure the drives (retrying up to startup_timeout), wait for the
        peers (``expected_subscribers``), start SYNC."""
        if self.config.virtual_drives:
            self.start_virtual_drives()
        self.bridge.connect()
        deadline = time.monotonic() + startup_timeout_s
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
            f"{self.config.channel}; units {self.bridge.units.describe()}"
        )
        if self.config.expected_subscribers and commands is not None and loop is not None:
            self.wait_for_peers(commands, loop, startup_timeout_s)
        self.bridge.start_realtime()

    def wait_for_peers(self, commands: Any, loop: Any, timeout_s: float) -> None:
        """``expected_subscribers`` /joint_states readers and an /effort_command publisher
        (the controller creates it once references flow), then a settle second: no state
        is published before its readers exist (volatile QoS), and the drives do not move
        before the controller is there."""
        deadline = time.monotonic() + timeout_s
        need = self.config.expected_subscribers
        while (self.joint_pub.get_subscription_count() < need
               or commands.get_publisher_count() < 1):
            if time.monotonic() > deadline:
                raise BridgeError(f"peers missing after {timeout_s:g} s: "
                                  f"{self.joint_pub.get_subscription_count()} of {need} "
                                  f"/joint_states readers, {commands.get_publisher_count()} "
                                  "/effort_command publishers")
            loop.wait(0.05)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            loop.wait(0.05)
        self.log.info(f"{need} /joint_states readers and a controller: starting SYNC")

    def close(self) -> None:
        outcome = self.bridge.close()
        if outcome is not None:
            text = f"stop on exit {outcome.text}"
            (self.log.info if outcome.confirmed else self.log.error)(text)
            self.publish_diagnostics(final=True)
        if self.drives is not None:
            self.drives.close()

    # ------------------------------------------------------------------ data path
    def _on_feedback(self, feedback: JointFeedback) -> None:
        """One SYNC sample: publish it while running (CAN receive thread)."""
        if not feedback.publish or STOP.requested or not self.node.context.ok():
            return  # soft start, bring-up, or stopping (the context may be shut down)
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
        trip = status.trip
        self.log.info(f"reset requested (trip: {trip.message if trip else 'none'})")
        accepted, message = self.bridge.reset()
        if not accepted:
            response.success = status.state is BridgeState.RUNNING
            response.message = message
            return response
        timeout = self.config.enable_timeout + 1.0
        if self.config.soft_start:
            timeout += 30.0  # the soft start's ramp, bounded by its own trip
        running = self.bridge.wait_for_state(BridgeState.RUNNING, timeout)
        status = self.bridge.status()
        response.success = bool(running)
        if running:
            response.message = f"{message}: drives in OPERATION ENABLED; the watchdog " \
                               "re-arms with the next command"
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

    def _on_stop(self, outcome: StopOutcome) -> None:
        if STOP.requested or not self.node.context.ok():
            return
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

    def publish_diagnostics(self, final: bool = False) -> None:
        """Publish /diagnostics (``final``: also while stopping, the stop's outcome)."""
        if (STOP.requested and not final) or not self.node.context.ok():
            return
        try:
            self.diag_pub.publish(self.build_diagnostics())
        except Exception as exc:  # the context went down meanwhile
            if not final:
                raise
            self.log.warning(f"final /diagnostics not published: {exc}")


def _bridge_level(status: BridgeStatus) -> tuple[int, str]:
    stop = status.stop_outcome
    if status.state is BridgeState.TRIPPED:
        trip = status.trip
        text = f"TRIPPED ({trip.kind}): {trip.message}" if trip else "TRIPPED"
        if status.holding:
            text += "; holding the pose"
        elif stop is not None:
            text += f"; stop {stop.text}"
        return LEVEL_ERROR, text + "; call ~/reset"
    if status.state in (BridgeState.STOPPING, BridgeState.CLOSED) and stop is not None:
        return (LEVEL_WARN if stop.confirmed else LEVEL_ERROR), f"stopped: {stop.text}"
    if status.state is BridgeState.RUNNING:
        return LEVEL_OK, "running"
    return LEVEL_WARN, status.state.value


def _loop_values(diag: LoopDiagnostics, status: BridgeStatus) -> None:
    trip = status.last_trip
    stop = status.stop_outcome
    values = {
        "bridge state": status.state.value,
        "trip reason": (f"{status.trip.kind}: {status.trip.message}" if status.trip else ""),
        "last trip": (f"{trip.kind}: {trip.message}" if trip else ""),
        "trips": status.trips,
        "stop outcome": stop.text if stop else "",
        "holding": str(status.holding).lower(),
        "SYNC source": status.sync_source,
        "SYNC rate [Hz]": f"{status.sync_rate_hz:.1f}",
        "SYNC period std [us]": f"{status.sync_period_std_us:.1f}",
        "SYNC max deviation [us]": f"{status.sync_max_deviation_us:.1f}",
        "longest cycle gap [ms]": f"{status.longest_cycle_gap_ms:.1f}",
        "SYNC pacing timeouts": status.pacing_timeouts,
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
        "commands I2t limited": status.i2t_limited,
        "commands while not running": status.commands_ignored_tripped,
        "CAN send errors": status.send_errors,
        "CAN error frames": status.error_frames,
        "CAN error passive": status.error_passive,
        "CAN bus off": status.bus_off_events,
        "CAN TX flushes": status.tx_flushes,
    }
    for key, value in values.items():
        diag.set_value(key, value)


def _drive_status(drive: Any, channel: str) -> DiagnosticStatus:
    status = DiagnosticStatus()
    status.name = f"{NODE_NAME}: drive joint_{drive.joint} (node {drive.node_id})"
    status.hardware_id = f"{channel}/node{drive.node_id}"
    if drive.state in ("FAULT", "FAULT REACTION ACTIVE") or not drive.configured:
        status.level = LEVEL_ERROR
    elif drive.state == "OPERATION ENABLED":
        status.level = LEVEL_OK
    else:
        status.level = LEVEL_WARN
    status.message = drive.state if drive.configured else f"{drive.state}; UNCONFIGURED " \
        "(rebooted): ~/reset configures it"
    pairs = [
        ("CiA 402 state", drive.state),
        ("statusword", f"0x{drive.statusword:04X}"),
        ("controlword", f"0x{drive.controlword:04X}"),
        ("NMT state", drive.nmt_state),
        ("configured", str(drive.configured).lower()),
        ("error code 0x603F", f"0x{drive.error_code:04X} {drive.error_text}".strip()),
        ("target torque [permille]", str(drive.target_torque_permille)),
        ("torque actual [permille]", str(drive.torque_actual_permille)),
        ("I2t [fraction of the limit]", f"{drive.i2t_fraction:.2f}"),
        ("TPDOs received", str(drive.tpdo_count)),
        ("TPDO age [ms]", f"{drive.tpdo_age_ns / 1e6:.1f}"),
        ("EMCY count", str(drive.emcy_count)),
        ("last EMCY", drive.last_emcy),
        ("identity 0x1018", drive.identity),
    ]
    status.values = [KeyValue(key=k, value=v) for k, v in pairs]
    return status


def _run_bringup(bridge_node: BridgeNode) -> int:
    """``bringup:=true``: the procedure, its report in the log; 0 when every joint measured."""
    from delta_can.bringup import BringupError, run_bringup, summary

    bridge = bridge_node.bridge
    config = bridge_node.config
    log = bridge_node.log

    def advance() -> None:
        if STOP.requested:
            raise BringupError("stopped")
        if bridge.wait_for_feedback(bridge.cycle + 1, 1.0) is None:
            raise BringupError("no sample from the drives within 1 s")

    log.info("bring-up: one drive at a time, arms resting on their hanging stops, "
             f"{config.bringup_torque:g} N*m, {config.bringup_speed:g} rad/s")
    try:
        results = run_bringup(bridge, advance, torque=config.bringup_torque,
                              speed=config.bringup_speed, timeout_s=config.bringup_timeout)
    except BringupError as exc:
        log.error(f"bring-up stopped: {exc}")
        return EXIT_BRIDGE_FAILED
    for result in results:
        for line in result.lines():
            log.info(f"bring-up: {line}")
    log.info("bring-up: for the params file: " + "; ".join(summary(results)))
    complete = all(r.direction is not None and r.position_offset is not None for r in results)
    return 0 if complete else EXIT_BRIDGE_FAILED


def _run(session: RosSession) -> int | None:
    from delta_common.ros_params import declare_parameters

    node = session.create_node(NODE_NAME)
    params = declare_parameters(node, node_param_specs())
    # Every thread of the process (CAN receive threads, the cycle, the hosted drives, the
    # ROS side) under SCHED_FIFO when asked; threads started later inherit it.
    apply_realtime_priority(node, int(params.realtime_priority))
    bridge_node = BridgeNode(node, params)
    session.on_close(bridge_node.close)
    loop = FastLoop(node)
    commands = loop.create_subscription(JointState, qos.EFFORT_COMMAND,
                                        qos.data_qos(int(params.qos_depth)), raw=True)
    session.on_close(loop.close)
    try:
        bridge_node.start(bridge_node.config.startup_timeout, commands, loop)
    except (BridgeError, ConfigError) as exc:
        node.get_logger().error(f"bridge did not start: {exc}")
        return EXIT_BRIDGE_FAILED
    if bridge_node.config.bringup:
        return _run_bringup(bridge_node)
    while True:
        if loop.wait(0.1):
            while (msg := loop.take(commands)) is not None:
                bridge_node.on_command(msg)


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``delta_can_bridge``."""
    return run_node(NODE_NAME, _run, argv)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
