"""TDCFOS through the CANopen bridge, end to end: ``python -m delta_bench.can_end_to_end``.

Runs scenario 1 with the real controller (TDCFOS, ``mode:=realtime``) and trajectory nodes
against, in turn:

* the realtime simulator (``delta_simulator mode:=realtime``);
* ``delta_can_bridge virtual_drives:=true`` on the wall clock (``sync_pacing:=wall_clock``);
* the same bridge with ``sync_pacing:=command`` (each SYNC waits for the answer to the
  previous sample: the lockstep simulator's timing over CAN; what the suite's
  test_can_end_to_end.py runs),

and prints each run's tracking RMSE norm (``/joint_states`` and ``/reference`` paired by
stamp over the scenario), the bridge's SYNC figures and command latency, and the load
average, next to the lockstep graph's (= headless) figure. docs/can_bridge.md, "End to
end", has the results. :func:`run_bridge_graph` is also the test's graph runner.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from delta_bench.listener import LoopListener
from delta_common.cdr import peek_stamp_ns
from delta_common.processes import NodeProcess, ProcessSet, lease_domain_id
from delta_common.realtime import fifo_permitted
from delta_control.metrics import TrackingMetrics, tracking_metrics
from delta_experiment.graph import node_argv

SCENARIO = "scenario1"
#: References well ahead (the most the trajectory node takes): a trajectory node starved
#: for a moment must not leave the controller without a reference.
LOOKAHEAD = 100
#: Bridge settings for this shared 2-core VM: one 8-byte TPDO per drive (3 frames a cycle
#: fewer for the process to carry), and TPDO / command watchdogs that a few late cycles of a
#: loaded machine do not trip (the shipped 10 ms / 5 ms are for a real-time host).
SHARED_VM = ("pdo_layout:=compact", "command_watchdog:=0.2", "tpdo_timeout:=0.2")
#: ``sync_pacing: command`` and what goes with it: each SYNC waits (up to 2 s) for the
#: answer to the previous sample (enabling and soft start: for the drives' TPDOs); the
#: bridge starts its SYNC once the controller, the trajectory and this listener are there
#: (``expected_subscribers``), and soft-starts the arms onto the path start (they sag while
#: the drives enable) before the first sample is published.
PACED = ("sync_pacing:=command", "pacing_timeout:=2.0", "stall_timeout:=3.0",
         "expected_subscribers:=3", "soft_start:=true", "soft_start_tolerance:=0.0003")
BRIDGE_STATUS = "delta_can_bridge: loop"


class _Listener(LoopListener):
    """``/joint_states``, ``/reference`` (raw, by stamp) and ``/diagnostics`` in a thread
    of this process (its DDS threads under SCHED_FIFO where permitted, as the graph's)."""

    def __init__(self, domain: int) -> None:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self.raw: dict[str, list[Any]] = {"states": [], "refs": [], "diags": []}
        #: Stamps of the raw states and references as they come (O(1) each, no decoding:
        #: the test's thread polls them while this thread keeps up with the stream).
        self.stamps: dict[str, list[int]] = {"states": [], "refs": []}
        super().__init__(domain, "can_e2e_listener", priority=_priority(),
                         args=["delta_bench"])

    def _subscribe(self, loop: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory

        from delta_common import qos

        self.subs = {
            "states": loop.create_subscription(JointState, qos.JOINT_STATES,
                                               qos.data_qos(1000), raw=True),
            "refs": loop.create_subscription(JointTrajectory, qos.REFERENCE,
                                             qos.data_qos(1000), raw=True),
            "diags": loop.create_subscription(DiagnosticArray, qos.DIAGNOSTICS,
                                              qos.diagnostics_qos()),
        }

    def _take(self, loop: Any) -> None:
        for name, sub in self.subs.items():
            while (msg := loop.take(sub)) is not None:
                self.raw[name].append(msg)
                if name in self.stamps and (stamp := peek_stamp_ns(msg)) is not None:
                    self.stamps[name].append(stamp)

    def states(self) -> dict[int, Any]:
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import JointState

        from delta_common.messages import header_stamp_ns

        return {header_stamp_ns(m): m for m in
                (deserialize_message(r, JointState) for r in list(self.raw["states"]))}

    def references(self) -> dict[int, Any]:
        from rclpy.serialization import deserialize_message
        from trajectory_msgs.msg import JointTrajectory

        from delta_common.messages import header_stamp_ns

        return {header_stamp_ns(m): m for m in
                (deserialize_message(r, JointTrajectory) for r in list(self.raw["refs"]))}

    def bridge_values(self) -> dict[str, str]:
        for array in reversed(self.raw["diags"]):
            for status in array.status:
                if status.name == BRIDGE_STATUS:
                    return {kv.key: kv.value for kv in status.values}
        return {}

    def close(self) -> None:
        self.stop()
        if self.error is not None:
            raise AssertionError(f"the listener's thread failed: {self.error!r}")


@dataclass
class GraphRun:
    """One run's tracking over the scenario, and what the plant side reported."""

    metrics: TrackingMetrics
    paired: int  # slots with a state and its reference
    q: np.ndarray
    q_d: np.ndarray
    diagnostics: dict[str, str] = field(default_factory=dict)
    log: str = ""


def _pair(listener: _Listener, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """States and references of the same stamps over the scenario's ``steps`` from the
    path's start (the trajectory's first point is stamped with the first sample, so the
    window does not move when this listener missed the first samples)."""
    states, refs = listener.states(), listener.references()
    if not states or not refs:
        raise AssertionError(f"{len(states)} /joint_states and {len(refs)} /reference received")
    first = min(min(refs), min(states))
    window = [s for s in sorted(states) if s - first <= (steps - 1) * 1_000_000 and s in refs]
    if not window:
        raise AssertionError("no state paired with its reference")
    return (np.array([states[s].position for s in window]),
            np.array([refs[s].points[0].positions for s in window]))


def _covered(listener: _Listener, steps: int) -> bool:
    stamps = listener.stamps["states"]
    return len(stamps) >= steps // 2 and \
        stamps[-1] - stamps[0] > (steps - 1) * 1_000_000 + 50_000_000


def _controller_and_trajectory(procs: ProcessSet, priority: int) -> None:
    procs.start("controller", node_argv("delta_control.node", "law:=tdcfos", "mode:=realtime",
                                        f"realtime_priority:={priority}"))
    procs.start("trajectory", node_argv("delta_traj.node", f"scenario:={SCENARIO}",
                                        f"lookahead:={LOOKAHEAD}",
                                        f"realtime_priority:={priority}"))


def _priority() -> int:
    return 50 if fifo_permitted(50) else 0


def _run_graph(domain: int, logs: Path, steps: int, plant: str, module: str,
               params: Sequence[str],
               finish: Callable[[ProcessSet, NodeProcess, _Listener], str]) -> GraphRun:
    """The controller and trajectory nodes, the plant node ``plant`` (``module`` with
    ``params``; all at the realtime priority where permitted) and this process's listener.

    ``finish(procs, plant_process, listener)`` waits for the run, stops the processes and
    returns the plant's log, raising AssertionError when the run failed; then the states
    and references over ``steps`` are paired.
    """
    priority = _priority()
    listener = _Listener(domain)
    try:
        with ProcessSet(domain, logs) as procs:
            _controller_and_trajectory(procs, priority)
            node = procs.start(plant, node_argv(module, f"realtime_priority:={priority}",
                                                *params))
            log = finish(procs, node, listener)
        q, q_d = _pair(listener, steps)
        values = listener.bridge_values()
    finally:
        listener.close()
    return GraphRun(tracking_metrics(q_d, q), len(q), q, q_d, values, log)


def run_simulator_graph(domain: int, logs: Path, steps: int) -> GraphRun:
    """The realtime simulator graph over ``steps`` (+ a margin)."""
    def finish(procs: ProcessSet, sim: NodeProcess, listener: _Listener) -> str:
        code = sim.wait(180)
        log = sim.read_log()
        procs.stop_all()
        if code != 0:
            raise AssertionError(f"simulator exited {code}: {log[-3000:]}")
        return log

    return _run_graph(domain, logs, steps, "simulator", "delta_sim.node",
                      ("mode:=realtime", f"steps:={steps + 100}", "expected_subscribers:=3"),
                      finish)


def run_bridge_graph(domain: int, logs: Path, steps: int,
                     extra: Sequence[str] = ()) -> GraphRun:
    """The bridge graph (``virtual_drives:=true``, PyBullet) until the scenario is covered.

    Raises AssertionError (with the bridge's log) when the bridge trips, exits or the run
    does not cover the scenario within two minutes.
    """
    def finish(procs: ProcessSet, bridge: NodeProcess, listener: _Listener) -> str:
        deadline = time.monotonic() + 120.0
        while not _covered(listener, steps):
            log = bridge.read_log()
            if time.monotonic() > deadline or not bridge.running() or "TRIP" in log:
                raise AssertionError(log[-4000:])
            time.sleep(0.25)
        time.sleep(0.6)  # one more /diagnostics report
        alive = {p.name: p.running() for p in procs}
        results = procs.stop_all()
        log = bridge.read_log()
        if not all(alive.values()) or results["bridge"].returncode != 0:
            raise AssertionError(f"{alive}, bridge exit {results['bridge'].returncode}: "
                                 f"{log[-3000:]}")
        return log

    return _run_graph(domain, logs, steps, "bridge", "delta_can.bridge_node",
                      ("interface:=virtual", "channel:=e2e", "bus_options:=['']",
                       "virtual_drives:=true", "virtual_plant:=pybullet",
                       "diagnostics_period:=0.5", *SHARED_VM, *extra), finish)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m delta_bench.can_end_to_end",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--logs", default="/tmp/delta_bench_can_e2e", help="process logs")
    args = parser.parse_args(argv)
    from delta_experiment.headless import run_episode

    lockstep = run_episode("tdcfos", SCENARIO)
    steps = len(lockstep.t)
    print(f"lockstep graph (= headless): RMSE norm {lockstep.metrics.rmse_norm:.3e} rad")
    runs = (("realtime simulator graph", lambda d, p: run_simulator_graph(d, p, steps)),
            ("bridge graph, wall clock", lambda d, p: run_bridge_graph(d, p, steps)),
            ("bridge graph, sync_pacing command",
             lambda d, p: run_bridge_graph(d, p, steps, PACED)))
    for name, run in runs:
        load = os.getloadavg()[0]
        # A domain of its own per run: the endpoints of the last run's processes, not yet
        # gone from discovery, would count as this run's readers (expected_subscribers).
        with lease_domain_id(range(60, 70)) as domain:
            try:
                result = run(domain, Path(args.logs) / name.replace(" ", "_"))
            except AssertionError as exc:
                last = [line for line in str(exc).splitlines() if "TRIP" in line][-1:]
                print(f"{name}: FAILED at load {load:.1f}: {(last or [str(exc)[-300:]])[0]}",
                      flush=True)
                continue
        values = result.diagnostics
        extra = ", ".join(f"{k} {values[k]}" for k in (
            "SYNC rate [Hz]", "latency p50 [us]", "latency p99 [us]",
            "SYNC pacing timeouts", "commands clamped") if k in values)
        print(f"{name}: RMSE norm {result.metrics.rmse_norm:.3e} rad, MAE "
              f"{result.metrics.mae_max:.3e}, {result.paired} of {steps} slots paired, "
              f"load {load:.1f}" + (f"; {extra}" if extra else ""), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
