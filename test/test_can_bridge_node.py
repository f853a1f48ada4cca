"""delta_can_bridge and delta_virtual_drives as processes, over udp_multicast and DDS.

The test process plays the controller: it answers every /joint_states with an
/effort_command, then stops answering (the watchdog trips, /diagnostics says why), then
calls the ~/reset service. Generous timeouts: the 1 kHz contract itself is checked by
the core tests and measured by delta_bench.can_sync, not asserted here.
"""

from __future__ import annotations

import os
import random
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from delta_common.processes import ProcessSet, lease_domain_id

PY = sys.executable
DOMAINS = range(60, 70)
pytestmark = pytest.mark.nodes


@pytest.fixture(scope="module")
def domain() -> Iterator[int]:
    with lease_domain_id(DOMAINS) as domain_id:
        yield int(domain_id)


@pytest.fixture
def ros_node(domain: int) -> Iterator[object]:
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain,
               signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("can_bridge_probe", context=context)
    try:
        yield node
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)


def test_bridge_node_publishes_takes_commands_trips_and_resets(
        tmp_path: Path, domain: int, ros_node: object) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    from delta_common import qos

    node = ros_node
    port = random.randint(43200, 43999)  # own udp_multicast port: no crosstalk
    states: list[JointState] = []
    reports: list[DiagnosticArray] = []
    answering = {"on": True}
    command_pub = node.create_publisher(JointState, qos.EFFORT_COMMAND, qos.data_qos())
    hold: dict[str, np.ndarray] = {}

    def on_state(msg: JointState) -> None:
        states.append(msg)
        if not answering["on"]:
            return
        q = np.asarray(msg.position)
        hold.setdefault("q", q.copy())
        cmd = JointState()
        cmd.header.stamp = msg.header.stamp
        cmd.name = ["joint_1", "joint_2", "joint_3"]
        cmd.effort = (2.0 * (hold["q"] - q) - 0.05 * np.asarray(msg.velocity)).tolist()
        command_pub.publish(cmd)

    node.create_subscription(JointState, qos.JOINT_STATES, on_state, qos.data_qos())
    node.create_subscription(DiagnosticArray, qos.DIAGNOSTICS, reports.append,
                             qos.diagnostics_qos())
    reset = node.create_client(Trigger, "/delta_can_bridge/reset")
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)

    def spin_until(predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
            if predicate():
                return True
        return False

    def bridge_status() -> dict[str, str]:
        for report in reversed(reports):
            for status in report.status:
                if status.name == "delta_can_bridge: loop":
                    values = {kv.key: kv.value for kv in status.values}
                    values["_level"] = str(int.from_bytes(status.level, "little")
                                           if isinstance(status.level, bytes) else status.level)
                    values["_message"] = status.message
                    return values
        return {}

    with ProcessSet(domain, tmp_path / "logs") as procs:
        drives = procs.start("drives", [PY, "-m", "delta_can.virtual_drives",
                                        "--bus-option", f"port={port}"])
        bridge = procs.start("bridge", [
            PY, "-m", "delta_can.bridge_node", "--ros-args",
            "-p", f"bus_options:=[port={port}]",
            "-p", "command_watchdog:=1.5", "-p", "tpdo_timeout:=2.0", "-p", "stall_timeout:=0.9",
            "-p", "consumer_heartbeat_time:=5.0",  # udp_multicast here stalls for > 1 s
            "-p", "diagnostics_period:=0.2", "-p", "soft_start:=false",
        ])
        try:
            assert spin_until(lambda: len(states) > 20, 30.0), bridge.read_log()
            spin_until(lambda: False, 1.5)
            last = states[-1]
            assert list(last.name) == ["joint_1", "joint_2", "joint_3"]
            assert len(last.position) == len(last.velocity) == len(last.effort) == 3
            assert np.all(np.isfinite(last.position)) and np.all(np.abs(last.effort) < 3.0)
            assert spin_until(lambda: bridge_status().get("bridge state") == "running", 15.0), \
                bridge_status()
            status = bridge_status()
            # No rate assertion (machine load): the rate is measured by delta_bench.can_sync.
            assert int(status["samples published"]) > 20, status
            assert int(status["commands accepted"]) > 10, status
            drive_names = {s.name for s in reports[-1].status}
            assert "delta_can_bridge: drive joint_2 (node 2)" in drive_names

            answering["on"] = False  # the controller goes silent: watchdog trip
            assert spin_until(lambda: bridge_status().get("bridge state") == "tripped", 15.0)
            status = bridge_status()
            assert "command_watchdog" in status["trip reason"]
            assert status["_level"] == "2" and "reset" in status["_message"]

            answering["on"] = True
            hold.clear()
            assert reset.wait_for_service(timeout_sec=5.0)
            future = reset.call_async(Trigger.Request())
            assert spin_until(future.done, 30.0), bridge.read_log()[-3000:]
            assert future.result().success, future.result().message
            assert spin_until(lambda: bridge_status().get("bridge state") == "running", 15.0)
            assert drives.running() and bridge.running()
        finally:
            results = procs.stop_all()
    assert results["bridge"].returncode == 0, procs["bridge"].read_log()
    assert "TRIP (command_watchdog)" in procs["bridge"].read_log()
    executor.shutdown(timeout_sec=0.1)
