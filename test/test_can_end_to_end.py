"""Issue 17, item 6: TDCFOS through the CANopen bridge, end to end, in real time.

The graph as a user runs it, twice in the same minute, with the plant swapped:

1. the realtime **simulator** graph: ``delta_simulator`` (``mode:=realtime``), the REAL
   controller node (TDCFOS, ``mode:=realtime``) and the trajectory node (scenario 1);
2. the **bridge** graph: the same controller and trajectory, and ``delta_can_bridge`` with
   ``virtual_drives:=true``: three simulated CiA 402 drives (canopen ``LocalNode``s behind
   the PyBullet plant) hosted in the bridge's process on python-can's ``virtual`` bus,
   because udp_multicast between processes cannot hold 1 kHz on this VM
   (docs/can_bridge.md). SYNC, RPDOs, TPDOs, heartbeat and the CiA 402 state machine run as
   CAN frames; the hosted drives keep the realtime simulator's timing (one plant step per
   SYNC under the command that reached them before it).

Each run's ``/joint_states`` and ``/reference`` are paired by stamp over the scenario (2.96
s from the first sample). The bridge graph must not trip and must track within 5x the
simulator graph's RMSE norm, the realtime simulator graph of the same minute (both suffer
the same machine load) or the lockstep graph's (= headless), whichever is larger. The load
average and both figures are printed.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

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
from delta_control.metrics import TrackingMetrics, tracking_metrics
from delta_experiment.headless import run_episode

pytestmark = [pytest.mark.nodes, pytest.mark.slow]

SCENARIO = "scenario1"
#: The acceptance bound: RMSE norm within this factor of the simulator graph's.
RMSE_FACTOR = 5.0
#: At least this share of the scenario's slots must have a sample and a reference as the
#: test's own listener received them (a Python listener on a loaded machine misses some).
MIN_SAMPLE_SHARE = 0.5
#: References well ahead (the most the trajectory node takes): a trajectory node starved
#: for a moment must not leave the controller without a reference.
LOOKAHEAD = 100
#: Bridge settings for this shared 2-core VM (docs/can_bridge.md, "End to end"): one 8-byte
#: TPDO per drive (3 frames a cycle fewer for the process to carry; the controller reads
#: positions and efforts), and TPDO / command watchdogs that a few late cycles of a loaded
#: machine do not trip (the shipped 10 ms / 5 ms are for a real-time host).
SHARED_VM = ("pdo_layout:=compact", "command_watchdog:=0.2", "tpdo_timeout:=0.2")
TOPICS = ((qos.JOINT_STATES, JointState), (qos.REFERENCE, JointTrajectory),
          (qos.DIAGNOSTICS, DiagnosticArray))


def _paired(listener: TopicListener, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(q, q_d) of the slots of the scenario that have a state and a reference."""
    messages = listener.messages
    states, refs = messages[qos.JOINT_STATES], messages[qos.REFERENCE]
    first = min(states)
    window = [s for s in sorted(states) if s - first <= (steps - 1) * 1_000_000 and s in refs]
    return (np.array([states[s].position for s in window]),
            np.array([refs[s].points[0].positions for s in window]))


def _covered(listener: TopicListener, steps: int) -> bool:
    raw = listener.raw[qos.JOINT_STATES]
    if len(raw) < steps // 2:
        return False
    stamps = listener.messages[qos.JOINT_STATES]
    return max(stamps) - min(stamps) > (steps - 1) * 1_000_000 + 50_000_000


def _controller_and_trajectory(procs: ProcessSet, priority: int) -> None:
    procs.start("controller", node_argv("delta_control.node", "law:=tdcfos", "mode:=realtime",
                                        f"realtime_priority:={priority}"))
    procs.start("trajectory", node_argv("delta_traj.node", f"scenario:={SCENARIO}",
                                        f"lookahead:={LOOKAHEAD}",
                                        f"realtime_priority:={priority}"))


def run_simulator_graph(domain: int, logs: Path, steps: int, priority: int) -> TrackingMetrics:
    listener = TopicListener(domain, TOPICS[:2])
    try:
        with ProcessSet(domain, logs) as procs:
            _controller_and_trajectory(procs, priority)
            sim = procs.start("simulator", node_argv(
                "delta_sim.node", "mode:=realtime", f"steps:={steps + 100}",
                "expected_subscribers:=3", f"realtime_priority:={priority}"))
            assert sim.wait(120) == 0, sim.read_log()[-3000:]
            procs.stop_all()
        q, q_d = _paired(listener, steps)
    finally:
        listener.close()
    assert len(q) >= MIN_SAMPLE_SHARE * steps, f"simulator graph: {len(q)} of {steps} paired"
    return tracking_metrics(q_d, q)


def run_bridge_graph(domain: int, logs: Path, steps: int,
                     priority: int) -> tuple[TrackingMetrics, dict[str, str], str]:
    listener = TopicListener(domain, TOPICS)
    try:
        with ProcessSet(domain, logs) as procs:
            _controller_and_trajectory(procs, priority)
            bridge = procs.start("bridge", node_argv(
                "delta_can.bridge_node", "interface:=virtual", "channel:=e2e",
                "bus_options:=['']", "virtual_drives:=true", "virtual_plant:=pybullet",
                f"realtime_priority:={priority}", "diagnostics_period:=0.5", *SHARED_VM))
            listener.wait_for_publishers([qos.JOINT_STATES], timeout_s=90.0)
            deadline = time.monotonic() + 120.0
            while not _covered(listener, steps):
                log = bridge.read_log()
                assert time.monotonic() < deadline, log[-4000:]
                assert bridge.running() and "TRIP" not in log, log[-4000:]
                time.sleep(0.25)
            time.sleep(0.6)  # one more /diagnostics report
            alive = {p.name: p.running() for p in procs}
            results = procs.stop_all()
            log = bridge.read_log()
        assert all(alive.values()), alive
        assert results["bridge"].returncode == 0, log[-4000:]
        q, q_d = _paired(listener, steps)
        arrays = [deserialize_message(raw, DiagnosticArray)
                  for raw in listener.raw[qos.DIAGNOSTICS]]
    finally:
        listener.close()
    reports = [st for arr in arrays for st in arr.status if st.name == "delta_can_bridge: loop"]
    assert reports, "no /diagnostics from the bridge"
    assert len(q) >= MIN_SAMPLE_SHARE * steps, f"bridge graph: {len(q)} of {steps} paired"
    assert np.all(np.ptp(q_d, axis=0) > 0.1)  # the robot really moved along the path
    return tracking_metrics(q_d, q), {kv.key: kv.value for kv in reports[-1].values}, log


def test_tdcfos_tracks_scenario1_through_the_bridge(tmp_path: Path) -> None:
    lockstep = run_episode("tdcfos", SCENARIO).metrics  # = the lockstep graph (test_graph_*)
    steps = round(2.7564735815908783e3) + 201  # scenario 1 + the 0.2 s settle, 1 kHz
    priority = 50 if fifo_permitted(50) else 0
    with lease_domain_id(range(60, 70)) as domain:
        load0 = os.getloadavg()[0]
        simulator = run_simulator_graph(domain, tmp_path / "simulator", steps, priority)
        load1 = os.getloadavg()[0]
        bridge, values, log = run_bridge_graph(domain, tmp_path / "bridge", steps, priority)
        load2 = os.getloadavg()[0]
    reference = max(simulator.rmse_norm, lockstep.rmse_norm)
    print(f"\nload average {load0:.1f} / {load1:.1f} / {load2:.1f}; RMSE norm: lockstep "
          f"{lockstep.rmse_norm:.3e}, realtime simulator graph {simulator.rmse_norm:.3e}, "
          f"bridge graph {bridge.rmse_norm:.3e} rad (bound {RMSE_FACTOR * reference:.3e}); "
          f"bridge MAE {bridge.mae_max:.3e}; " + ", ".join(
              f"{k} {values.get(k)}" for k in ("SYNC rate [Hz]", "overruns (late cycles)",
                                              "latency p50 [us]", "latency p99 [us]",
                                              "commands clamped", "trips")))
    assert values["trips"] == "0", values
    assert "stop on exit confirmed by SDO" in log, log[-3000:]
    assert bridge.rmse_norm < RMSE_FACTOR * reference, (bridge.rmse_norm, reference)
