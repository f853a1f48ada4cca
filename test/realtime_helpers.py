"""Helpers of the realtime graph tests (issue 13): a listener that keeps the DDS source
timestamps, and the realtime graph itself, started as real processes.

Timing is measured from stamps and source timestamps, never from the test's own wall
clock: on a shared 2-core machine the test process is one of many. Where the kernel
permits SCHED_FIFO (root, CAP_SYS_NICE, ``ulimit -r``) the graph runs at
:data:`GRAPH_PRIORITY`, so the other jobs cannot starve it, and the listener below every
graph (:data:`LISTENER_PRIORITY`); elsewhere everything runs under normal scheduling.
:data:`GRAPH_PRIORITY` is above the runner's default 50 on purpose: on this shared machine
other realtime graphs (benchmarks, other tests) run at 50, and SCHED_FIFO does not share a
core between equal priorities; a 1 kHz robot loop is the top priority of its machine.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from delta_bench.listener import LoopListener
from delta_common.cdr import stamp_ns
from delta_common.config import load_scenarios
from delta_common.realtime import fifo_permitted

GRAPH_PRIORITY = 80
#: The listener runs under SCHED_FIFO below every graph of the machine (theirs at 50): at
#: normal scheduling, even at nice -10, it lost whole seconds of states on the loaded
#: machine. It only copies bytes.
LISTENER_PRIORITY = 45
MS = 1_000_000


def graph_priority() -> int:
    """SCHED_FIFO priority for the graph's nodes here (0: not permitted)."""
    return GRAPH_PRIORITY if fifo_permitted(GRAPH_PRIORITY) else 0


@dataclass
class Sample:
    """One message as the listener took it."""

    source_ns: int  # DDS source timestamp (the publisher's clock when it wrote the sample)
    values: tuple[float, ...]


@dataclass
class Recording:
    states: dict[int, Sample] = field(default_factory=dict)      # q (3) + effort (3)
    commands: dict[int, Sample] = field(default_factory=dict)    # effort (3)
    references: dict[int, Sample] = field(default_factory=dict)  # q_d (3)
    reports: dict[str, list[dict[str, str]]] = field(default_factory=dict)


class RealtimeListener(LoopListener):
    """Takes ``/joint_states``, ``/effort_command``, ``/reference`` and ``/diagnostics`` in
    its own thread (a FastLoop, messages with their sample info), SCHED_FIFO
    :data:`LISTENER_PRIORITY` where permitted (its DDS threads too: they are created under
    it), best effort (it cannot hold the graph's writers up). Per stamp the first
    sample is kept (the graph's comes first), and stamps beyond ``max_stamp_ns`` are
    dropped: what a rogue publisher sends is not recorded."""

    def __init__(self, domain_id: int, priority: int = LISTENER_PRIORITY,
                 max_stamp_ns: int = 10**12) -> None:
        self.recording = Recording()
        self.max_stamp = max_stamp_ns  # stamps beyond the run are not the graph's
        self.foreign = 0  # messages not kept (see _take)
        super().__init__(domain_id, "realtime_listener", priority=priority,
                         run_priority=priority)

    def _subscribe(self, loop: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory

        from delta_common import qos
        from delta_common.messages import (
            effort_command_codec,
            joint_states_codec,
            reference_codec,
        )

        # Best effort: a reliable reader that falls behind makes the graph's reliable
        # writers block (Fast DDS's max_blocking_time, 100 ms: seen as 101 ms state
        # periods); a best-effort one only loses samples, which the tests count.
        depth = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000,
                           reliability=ReliabilityPolicy.BEST_EFFORT,
                           durability=DurabilityPolicy.VOLATILE)
        self.subs = {
            "states": (loop.create_subscription(JointState, qos.JOINT_STATES, depth,
                                                raw=True), joint_states_codec()),
            "commands": (loop.create_subscription(JointState, qos.EFFORT_COMMAND, depth,
                                                  raw=True), effort_command_codec()),
            "references": (loop.create_subscription(JointTrajectory, qos.REFERENCE, depth,
                                                    raw=True), reference_codec()),
        }
        self.diag_sub = loop.create_subscription(DiagnosticArray, qos.DIAGNOSTICS,
                                                 qos.diagnostics_qos())
        self._raws: dict[str, list[tuple[bytes, int]]] = {name: [] for name in self.subs}

    def _take(self, loop: Any) -> None:
        """Takes and keeps raw bytes with their source timestamps (cheap: the listener adds
        little to the machine's realtime load); :meth:`close` decodes them."""
        for name, (sub, _codec) in self.subs.items():
            store = self._raws[name]
            while (got := loop.take_with_info(sub)) is not None:
                store.append((got[0], got[1]["source_timestamp"]))
        while (got := loop.take_with_info(self.diag_sub)) is not None:
            for status in got[0].status:
                self.recording.reports.setdefault(status.name.split(":")[0], []).append(
                    {kv.key: kv.value for kv in status.values})

    def _decode(self) -> None:
        rec = self.recording
        stores = {"states": rec.states, "commands": rec.commands, "references": rec.references}
        for name, (_sub, codec) in self.subs.items():
            store = stores[name]
            for raw, source_ns in self._raws[name]:
                stamp, values, reason = codec.decode(raw)
                if reason is not None or stamp in store or stamp > self.max_stamp:
                    # Not the graph's: a rogue repeats stamps the graph sent long before,
                    # or sends them far ahead (test/rogue_flood.py).
                    self.foreign += 1
                    continue
                store[stamp] = Sample(int(source_ns), tuple(values))

    def count(self, name: str) -> int:
        """Messages of ``name`` taken so far (any publisher)."""
        return len(self._raws[name])

    def publisher_count(self, name: str) -> int:
        return self.subs[name][0].get_publisher_count()

    def wait_for(self, predicate: Any, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if self.error is not None:
                raise AssertionError(f"listener failed: {self.error!r}")
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
            time.sleep(0.02)

    def close(self) -> None:
        if not self.stop():
            return
        if self.error is not None:
            raise AssertionError(f"listener failed: {self.error!r}")
        self._decode()


def scenarios_with_cycles(folder: Path, cycles: int) -> str:
    """A copy of scenarios.yaml whose paths repeat ``cycles`` times (a long moving run)."""
    scenarios = load_scenarios()
    scenarios["path"]["cycles"] = cycles
    path = folder / f"scenarios_{cycles}_cycles.yaml"
    path.write_text(yaml.safe_dump(scenarios))
    return str(path)


def stamp_of(raw: bytes) -> int:
    return stamp_ns(raw)


FLOOR_PROBE = """
import os, sys, time, json
priority, seconds = int(sys.argv[1]), float(sys.argv[2])
if priority:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:
        pass
late, n = [], int(seconds * 1000)
tick = time.perf_counter_ns()
for _ in range(n):
    tick += 1_000_000
    wait = tick - time.perf_counter_ns()
    if wait > 0:
        time.sleep(wait / 1e9)
    late.append(time.perf_counter_ns() - tick)
late.sort()
print(json.dumps({"ticks": n, "p99_us": late[int(0.99 * n)] / 1e3, "max_ms": late[-1] / 1e6,
                  "over_1ms": sum(x > 1_000_000 for x in late),
                  "over_5ms": sum(x > 5_000_000 for x in late)}))
"""


def platform_floor(priority: int, seconds: float = 2.0) -> dict:
    """The machine's own floor: a bare 1 kHz timer loop (no DDS, no work) in a child process
    at ``priority`` for ``seconds``, as docs/benchmarks.md's realtime section runs it. A
    tick more than 5 ms late is a stall no program could hide (hypervisor steal, the
    kernel throttling SCHED_FIFO)."""
    import json
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", FLOOR_PROBE, str(priority), str(seconds)],
                          capture_output=True, text=True, timeout=60, check=True)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    result["load"] = os.getloadavg()
    with open("/proc/stat") as stat:
        result["cpu_line"] = stat.readline().split()
    return result


def describe_floor(floor: dict) -> str:
    return (f"a bare 1 kHz timer loop at the same priority: {floor['over_5ms']} of "
            f"{floor['ticks']} ticks more than 5 ms late, {floor['over_1ms']} more than 1 ms, "
            f"p99 {floor['p99_us']:.0f} us, max {floor['max_ms']:.1f} ms "
            f"(load {tuple(round(x, 1) for x in floor['load'])})")
