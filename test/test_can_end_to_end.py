"""Issue 17, item 6: TDCFOS through the CANopen bridge, end to end, in real time.

Three processes over DDS, as a user runs them: the REAL controller node (TDCFOS,
``mode:=realtime``), the trajectory node (scenario 1), and ``delta_can_bridge`` with
``virtual_drives:=true``: the three simulated CiA 402 drives (canopen ``LocalNode``s behind
the PyBullet plant) hosted in the bridge's process on python-can's ``virtual`` bus, because
udp_multicast between processes cannot hold 1 kHz on this VM (docs/can_bridge.md, "Timing").
SYNC, RPDOs, TPDOs, heartbeat and the CiA 402 state machine all run as CAN frames.

The test listens to ``/joint_states`` and ``/reference`` and pairs them by stamp over the
scenario (2.96 s from the bridge's first published sample), then asks: tracking RMSE norm
within 5x the simulator's (the headless run, which the lockstep graph equals), no trip, and
the bridge's /diagnostics running at the end. The machine is shared: the bounds are
generous, the load is printed.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from graph_helpers import TopicListener, node_argv
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from delta_common import qos
from delta_common.processes import ProcessSet, lease_domain_id
from delta_common.realtime import fifo_permitted
from delta_control.metrics import tracking_metrics
from delta_experiment.headless import DEFAULT_SETTLE_S, run_episode

pytestmark = [pytest.mark.nodes, pytest.mark.slow]

SCENARIO = "scenario1"
#: The acceptance bound: RMSE norm within this factor of the simulator's.
RMSE_FACTOR = 5.0
#: At least this share of the scenario's SYNC slots must have a sample (the rest were
#: skipped as late on a loaded machine, counted as overruns).
MIN_SAMPLE_SHARE = 0.8
#: Bridge settings for this shared 2-core VM (docs/can_bridge.md, "End to end"): the one
#: 8-byte TPDO per drive (3 frames a cycle less for the process to carry; the controller
#: reads positions only), and watchdogs that a few late cycles of a loaded machine do not
#: trip (the shipped 5 ms / 10 ms are for a real-time host).
SHARED_VM = ("pdo_layout:=compact", "command_watchdog:=0.2", "tpdo_timeout:=0.2")
LOOKAHEAD = 100  # the largest the trajectory node takes


def test_tdcfos_tracks_scenario1_through_the_bridge(tmp_path) -> None:
    reference = run_episode("tdcfos", SCENARIO)
    steps = len(reference.t)  # scenario + settle, 1 kHz
    duration_ns = round((steps - 1) * 1e6)
    priority = 50 if fifo_permitted(50) else 0
    load_before = os.getloadavg()
    topics = ((qos.JOINT_STATES, JointState), (qos.REFERENCE, JointTrajectory),
              (qos.DIAGNOSTICS, DiagnosticArray))
    with lease_domain_id(range(60, 70)) as domain:
        listener = TopicListener(domain, topics)
        try:
            with ProcessSet(domain, tmp_path / "logs") as procs:
                procs.start("controller", node_argv(
                    "delta_control.node", "law:=tdcfos", "mode:=realtime",
                    f"realtime_priority:={priority}"))
                # References well ahead: a trajectory node starved for a moment by the
                # bridge's process must not leave the controller without a reference.
                procs.start("trajectory", node_argv(
                    "delta_traj.node", f"scenario:={SCENARIO}", f"lookahead:={LOOKAHEAD}",
                    f"realtime_priority:={priority}"))
                bridge = procs.start("bridge", node_argv(
                    "delta_can.bridge_node", "interface:=virtual", "channel:=e2e",
                    "bus_options:=['']", "virtual_drives:=true", "virtual_plant:=pybullet",
                    f"realtime_priority:={priority}", "diagnostics_period:=0.5",
                    *SHARED_VM))
                listener.wait_for_publishers([qos.JOINT_STATES], timeout_s=90.0)
                deadline = time.monotonic() + 90.0

                def covered() -> bool:
                    raw = listener.raw[qos.JOINT_STATES]
                    if len(raw) < 2:
                        return False
                    stamps = sorted(listener.messages[qos.JOINT_STATES])
                    return stamps[-1] - stamps[0] > duration_ns + 50_000_000

                while not covered():
                    log = bridge.read_log()
                    assert time.monotonic() < deadline, log[-4000:]
                    assert bridge.running() and "TRIP" not in log, log[-4000:]
                    time.sleep(0.25)
                time.sleep(0.6)  # one more /diagnostics report
                alive = {p.name: p.running() for p in procs}
                results = procs.stop_all()
                bridge_log = bridge.read_log()
        finally:
            listener.close()
    load_after = os.getloadavg()
    print(f"load average before {load_before}, after {load_after}")
    assert all(alive.values()), alive
    assert results["bridge"].returncode == 0, bridge_log[-4000:]
    assert "TRIP" not in bridge_log, bridge_log[-4000:]
    assert "stop on exit confirmed by SDO" in bridge_log, bridge_log[-4000:]

    messages = listener.messages
    states = messages[qos.JOINT_STATES]
    refs = messages[qos.REFERENCE]
    first = min(states)
    window = [s for s in sorted(states) if s - first <= duration_ns]
    paired = [s for s in window if s in refs]
    share = len(paired) / steps
    q = np.array([states[s].position for s in paired])
    q_d = np.array([refs[s].points[0].positions for s in paired])
    metrics = tracking_metrics(q_d, q)
    simulator = reference.metrics
    print(f"bridge RMSE norm {metrics.rmse_norm:.3e} rad (per joint {metrics.rmse}), MAE "
          f"{metrics.mae_max:.3e}; simulator {simulator.rmse_norm:.3e}; "
          f"{len(paired)} of {steps} slots paired; settle {DEFAULT_SETTLE_S} s")
    assert share >= MIN_SAMPLE_SHARE, f"only {len(paired)} of {steps} slots have a sample"
    # The robot really moved along the path, and tracked it.
    span = np.ptp(q_d, axis=0)
    assert np.all(span > 0.1), span
    assert metrics.rmse_norm < RMSE_FACTOR * simulator.rmse_norm, (
        f"RMSE norm {metrics.rmse_norm:.3e} rad, simulator {simulator.rmse_norm:.3e}")

    arrays = [deserialize_message(raw, DiagnosticArray)
              for raw in listener.raw[qos.DIAGNOSTICS]]
    reports = [st for arr in arrays for st in arr.status if st.name == "delta_can_bridge: loop"]
    assert reports, "no /diagnostics from the bridge"
    values = {kv.key: kv.value for kv in reports[-1].values}
    print({k: values[k] for k in ("SYNC rate [Hz]", "SYNC max deviation [us]",
                                  "overruns (late cycles)", "longest cycle gap [ms]",
                                  "commands accepted", "commands clamped", "trips")})
    assert values["trips"] == "0", values
