"""Helpers of the fault-injection tests (test_faults_*.py, issue 8).

:class:`GraphProbe` is one rclpy node inside the test process that records topics (raw
bytes with their arrival time), publishes rogue messages, and can act as a (rogue)
controller answering every ``/joint_states`` sample. Every message it publishes carries
``header.frame_id == ROGUE_FRAME`` so that the recordings can tell its own traffic apart
from the graph's.
"""

from __future__ import annotations

import bisect
import contextlib
import math
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from graph_helpers import SpinningNode
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from delta_common import qos
from delta_common.messages import JOINT_NAMES, header_stamp_ns, set_stamp
from delta_common.processes import ros_environment

ROGUE_FRAME = "rogue"
MS = 1_000_000  # one 1 ms step, ns


def wait_until(predicate: Callable[[], bool], timeout_s: float, what: str,
               poll_s: float = 0.02) -> None:
    """Poll ``predicate`` until true; AssertionError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)


@contextlib.contextmanager
def logs_on_failure(procs: Iterable[Any], probe: GraphProbe | None = None,
                    tail_chars: int = 1500) -> Iterator[None]:
    """Re-raise an AssertionError of the block with what a reader needs to tell why: the
    tail of every started process's log (its state: running or its return code) and the
    probe's message counts. A fixture's failure is reported once per test of its module;
    without the logs the cause (a node that exited, a stall, a discovery that never came)
    is gone with the run."""
    try:
        yield
    except AssertionError as exc:
        parts = [str(exc)]
        if probe is not None:
            parts.append("probe counts: " + ", ".join(
                f"{topic} {probe.count(topic)}" for topic in probe.raw))
        for proc in procs:
            state = "running" if proc.running() else f"exited {proc.returncode}"
            parts.append(f"--- {proc.name} ({state}), log tail:\n"
                         f"{proc.read_log()[-tail_chars:]}")
        raise AssertionError("\n".join(parts)) from exc


def joint_state(stamp_ns: int, *, effort: Sequence[float] = (), position: Sequence[float] = (),
                velocity: Sequence[float] = (), names: Sequence[str] = JOINT_NAMES,
                sec: int | None = None) -> JointState:
    """A JointState marked as rogue traffic (``sec`` overrides the stamp's seconds)."""
    msg = JointState()
    msg.header.frame_id = ROGUE_FRAME
    set_stamp(msg.header.stamp, stamp_ns)
    if sec is not None:
        msg.header.stamp.sec = sec
    msg.name = list(names)
    msg.position = [float(v) for v in position]
    msg.velocity = [float(v) for v in velocity]
    msg.effort = [float(v) for v in effort]
    return msg


@dataclass(frozen=True)
class Report:
    """One DiagnosticStatus as received: arrival time (monotonic s), level, message, values."""

    t: float
    name: str
    level: int
    message: str
    values: dict[str, str]

    def count(self, key: str) -> int:
        return int(self.values[key])


class GraphProbe(SpinningNode):
    """Records topics, publishes rogue messages, optionally answers states (own context)."""

    def __init__(self, domain_id: int, record: Iterable[tuple[str, Any]], *,
                 answer: Callable[[GraphProbe, JointState], None] | None = None,
                 name: str = "fault_probe") -> None:
        super().__init__(domain_id, name)
        self.types: dict[str, Any] = {}
        self.raw: dict[str, list[tuple[float, bytes]]] = {}
        self.subscriptions: dict[str, Any] = {}
        for topic, msg_type in record:
            store = self.raw.setdefault(topic, [])
            self.types[topic] = msg_type
            depth = qos.data_qos(1000) if topic != qos.DIAGNOSTICS else qos.diagnostics_qos()
            self.subscriptions[topic] = self.node.create_subscription(
                msg_type, topic, lambda raw, store=store: store.append((time.monotonic(), raw)),
                depth, raw=True)
        self.effort_pub = self.node.create_publisher(JointState, qos.EFFORT_COMMAND,
                                                     qos.data_qos())
        self.state_pub = self.node.create_publisher(JointState, qos.JOINT_STATES,
                                                    qos.data_qos())
        self._answer = answer
        self.answered = 0
        if answer is not None:
            self.node.create_subscription(JointState, qos.JOINT_STATES, self._on_state,
                                          qos.data_qos(1000))
        self.start_spinning()

    # -- spinning ---------------------------------------------------------------------------
    def _on_state(self, msg: JointState) -> None:
        if msg.header.frame_id == ROGUE_FRAME:
            return
        assert self._answer is not None
        self._answer(self, msg)
        self.answered += 1

    # -- graph ------------------------------------------------------------------------------
    def wait_for_publishers(self, topics: Iterable[str], timeout_s: float = 60.0, *,
                            count: int = 1) -> None:
        """Until each topic has ``count`` matched publishers (this probe's own included)."""
        for topic in topics:
            sub = self.subscriptions[topic]
            wait_until(lambda sub=sub: sub.get_publisher_count() >= count, timeout_s,
                       f"{count} publishers on {topic}")

    def wait_for_readers(self, commands: int, states: int, timeout_s: float = 60.0) -> None:
        """Until the rogue publishers have that many matched readers (own ones included)."""
        wait_until(lambda: self.effort_pub.get_subscription_count() >= commands, timeout_s,
                   f"{commands} readers of /effort_command")
        wait_until(lambda: self.state_pub.get_subscription_count() >= states, timeout_s,
                   f"{states} readers of /joint_states")

    # -- recordings -------------------------------------------------------------------------
    def count(self, topic: str, since: float = -math.inf) -> int:
        """Messages of ``topic`` arrived at or after ``since`` (cheap: no deserialisation)."""
        store = self.raw[topic]
        if since == -math.inf:
            return len(store)
        return len(store) - bisect.bisect_left(store, since, key=lambda item: item[0])

    def messages(self, topic: str, *, rogue: bool = False, since: float = -math.inf,
                 until: float = math.inf) -> list[tuple[float, Any]]:
        """``(arrival, message)`` of ``topic`` in arrival order; the graph's only by default."""
        msg_type = self.types[topic]
        out = []
        for t, raw in list(self.raw[topic]):
            if not since <= t < until:
                continue
            msg = deserialize_message(raw, msg_type)
            is_rogue = getattr(getattr(msg, "header", None), "frame_id", "") == ROGUE_FRAME
            if is_rogue == rogue:
                out.append((t, msg))
        return out

    def by_stamp(self, topic: str, **kwargs: Any) -> dict[int, Any]:
        """The graph's messages of ``topic`` by header stamp (ns)."""
        return {header_stamp_ns(m): m for _, m in self.messages(topic, **kwargs)}

    def reports(self, node_name: str) -> list[Report]:
        """The ``/diagnostics`` statuses of ``node_name`` in arrival order."""
        out = []
        for t, raw in list(self.raw[qos.DIAGNOSTICS]):
            array = deserialize_message(raw, DiagnosticArray)
            for status in array.status:
                if status.name.startswith(node_name):
                    out.append(Report(t, status.name, status.level[0] if isinstance(
                        status.level, bytes) else int(status.level), status.message,
                        {kv.key: kv.value for kv in status.values}))
        return out


@contextlib.contextmanager
def graph_probe(domain_id: int, record: Iterable[tuple[str, Any]],
                **kwargs: Any) -> Iterator[GraphProbe]:
    """A :class:`GraphProbe` for the block, closed at its end; an exception of its spin
    thread (a bug in a callback) fails the test."""
    probe = GraphProbe(domain_id, record, **kwargs)
    try:
        yield probe
    finally:
        probe.close()
    assert not probe.errors, probe.errors


def wait_for_report(probe: GraphProbe, node_name: str, predicate: Callable[[Report], bool],
                    timeout_s: float, what: str) -> Report:
    """The first report of ``node_name`` for which ``predicate`` holds (waits for it)."""
    found: list[Report] = []

    def check() -> bool:
        found[:] = [r for r in probe.reports(node_name) if predicate(r)][:1]
        return bool(found)

    wait_until(check, timeout_s, what, poll_s=0.2)
    return found[0]


def run_cli(argv: Sequence[str], domain_id: int, timeout_s: float = 60.0
            ) -> tuple[int | None, str, str]:
    """Run a node that should exit by itself: ``(returncode, stdout, stderr)``.

    Own process group; the whole group is killed if it outlives ``timeout_s``
    (returncode None then).
    """
    proc = subprocess.Popen(list(argv), env=ros_environment(domain_id),
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
        return proc.returncode, out.decode(errors="replace"), err.decode(errors="replace")
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        return None, out.decode(errors="replace"), err.decode(errors="replace")
