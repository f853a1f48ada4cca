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

import contextlib
import os
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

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


@contextlib.contextmanager
def thread_priority(priority: int) -> Iterator[bool]:
    """The calling thread under SCHED_FIFO ``priority`` for the block (threads it creates
    meanwhile inherit it); yields whether it is. ``priority`` 0: nothing changes."""
    moved = False
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            moved = True
        except (PermissionError, OSError):
            pass
    try:
        yield moved
    finally:
        if moved:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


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


class RealtimeListener:
    """Takes ``/joint_states``, ``/effort_command``, ``/reference`` and ``/diagnostics`` in
    its own thread (a FastLoop, messages with their sample info), SCHED_FIFO
    :data:`LISTENER_PRIORITY` where permitted (its DDS threads too: they are created under
    it), best effort (it cannot hold the graph's writers up). Per stamp the first
    sample is kept (the graph's comes first), and stamps beyond ``max_stamp_ns`` are
    dropped: what a rogue publisher sends is not recorded."""

    def __init__(self, domain_id: int, priority: int = LISTENER_PRIORITY,
                 max_stamp_ns: int = 10**12) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory

        from delta_common import qos
        from delta_common.fast_loop import FastLoop
        from delta_common.messages import (
            effort_command_codec,
            joint_states_codec,
            reference_codec,
        )

        self._rclpy = rclpy
        with thread_priority(priority) as self.fifo:
            self.context = rclpy.Context()
            rclpy.init(context=self.context, domain_id=domain_id)
            self.node = rclpy.create_node("realtime_listener", context=self.context)
            self.loop = FastLoop(self.node, housekeeping_period_s=None)
            # Best effort: a reliable reader that falls behind makes the graph's reliable
            # writers block (Fast DDS's max_blocking_time, 100 ms: seen as 101 ms state
            # periods); a best-effort one only loses samples, which the tests count.
            depth = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000,
                               reliability=ReliabilityPolicy.BEST_EFFORT,
                               durability=DurabilityPolicy.VOLATILE)
            self.subs = {
                "states": (self.loop.create_subscription(JointState, qos.JOINT_STATES, depth,
                                                         raw=True), joint_states_codec()),
                "commands": (self.loop.create_subscription(JointState, qos.EFFORT_COMMAND,
                                                           depth, raw=True),
                             effort_command_codec()),
                "references": (self.loop.create_subscription(JointTrajectory, qos.REFERENCE,
                                                             depth, raw=True),
                               reference_codec()),
            }
            self.diag_sub = self.loop.create_subscription(DiagnosticArray, qos.DIAGNOSTICS,
                                                          qos.diagnostics_qos())
        self.recording = Recording()
        self.max_stamp = max_stamp_ns  # stamps beyond the run are not the graph's
        self.foreign = 0  # messages not kept (see _run)
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self.priority = priority if self.fifo else 0
        self.thread = threading.Thread(target=self._run, name="realtime_listener", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        """Takes and keeps raw bytes with their source timestamps (cheap: the listener adds
        little to the machine's realtime load); :meth:`close` decodes them."""
        raws: dict[str, list[tuple[bytes, int]]] = {name: [] for name in self.subs}
        self._raws = raws
        try:
            with thread_priority(self.priority):
                while not self._stop.is_set():
                    if not self.loop.wait(0.1):
                        continue
                    for name, (sub, _codec) in self.subs.items():
                        store = raws[name]
                        while (got := self.loop.take_with_info(sub)) is not None:
                            store.append((got[0], got[1]["source_timestamp"]))
                    while (got := self.loop.take_with_info(self.diag_sub)) is not None:
                        for status in got[0].status:
                            self.recording.reports.setdefault(
                                status.name.split(":")[0], []).append(
                                {kv.key: kv.value for kv in status.values})
        except BaseException as exc:  # reported by close()
            if not self._stop.is_set():
                self.error = exc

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
        return len(self._raws[name]) if hasattr(self, "_raws") else 0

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
        if self._stop.is_set():
            return
        self._stop.set()
        self.thread.join(timeout=5)
        self.loop.close()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)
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
