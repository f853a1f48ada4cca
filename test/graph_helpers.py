"""Helpers of the tests that start the node graph as real processes over DDS."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from delta_common import qos
from delta_common.messages import header_stamp_ns
from delta_common.processes import ProcessSet, lease_domain_id
from delta_experiment.graph import node_argv

__all__ = ["PY", "STATE_TOPICS", "GraphArrays", "SpinningNode", "TopicListener",
           "graph_arrays", "node_argv", "run_lockstep_graph"]

PY = sys.executable


class SpinningNode:
    """An rclpy node with its own context in the test process; :meth:`start_spinning` runs
    its callbacks in a thread until :meth:`close` (exceptions of a callback are kept in
    ``errors`` for the test to see)."""

    def __init__(self, domain_id: int, name: str) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.errors: list[str] = []

    def start_spinning(self) -> None:
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception as exc:  # kept for the test to see (a bug in a callback)
                if self.context.ok() and not self._stop.is_set():
                    self.errors.append(f"{type(exc).__name__}: {exc}")

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)
        self.executor.shutdown(timeout_sec=1)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


class TopicListener(SpinningNode):
    """Stores the messages of ``topics`` by stamp."""

    def __init__(self, domain_id: int, topics: Iterable[tuple[str, Any]]) -> None:
        super().__init__(domain_id, "test_listener")
        self.raw: dict[str, list[bytes]] = {}
        self.types: dict[str, Any] = {}
        self.subscriptions: dict[str, Any] = {}
        for topic, msg_type in topics:
            self.raw[topic] = []
            self.types[topic] = msg_type
            self.subscriptions[topic] = self.node.create_subscription(
                msg_type, topic, self.raw[topic].append, qos.data_qos(1000), raw=True)
        self.start_spinning()

    def wait_for_publishers(self, topics: Iterable[str], timeout_s: float = 60.0) -> None:
        """Block until each topic has a matched publisher (so nothing is missed)."""
        deadline = time.monotonic() + timeout_s
        for topic in topics:
            while self.subscriptions[topic].get_publisher_count() < 1:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no publisher on {topic} within {timeout_s} s")
                time.sleep(0.05)

    @property
    def counts(self) -> dict[str, int]:
        return {topic: len(raw) for topic, raw in self.raw.items()}

    @property
    def messages(self) -> dict[str, dict[int, Any]]:
        """Deserialized messages by header stamp, per topic."""
        return {topic: {header_stamp_ns(m): m for m in
                        (deserialize_message(r, self.types[topic]) for r in raw)}
                for topic, raw in self.raw.items()}



STATE_TOPICS = ((qos.JOINT_STATES, JointState), (qos.EFFORT_COMMAND, JointState),
                (qos.PLATFORM_POSE, PointStamped))


def run_lockstep_graph(logs: Path, domains: range, steps: int, scenario: str,
                       *robot_params: str, law: str = "tdcfos") -> TopicListener:
    """The lockstep graph (controller, trajectory, simulator) as real processes for
    ``steps`` steps, every state topic taken by a listener in this process; the listener
    once every node has stopped cleanly (the controller and the trajectory still ran when
    the simulator ended). ``robot_params`` go to the trajectory and the simulator (e.g.
    ``robot_config:=<path>``)."""
    with lease_domain_id(domains) as domain:
        listener = TopicListener(domain, STATE_TOPICS)
        try:
            with ProcessSet(domain, logs) as procs:
                procs.start("controller", node_argv("delta_control.node", f"law:={law}"))
                procs.start("trajectory", node_argv("delta_traj.node", f"scenario:={scenario}",
                                                    *robot_params))
                listener.wait_for_publishers([qos.EFFORT_COMMAND])
                procs.start("simulator", node_argv("delta_sim.node", f"steps:={steps}",
                                                   "expected_subscribers:=3",
                                                   "lockstep_timeout:=30.0", *robot_params))
                code = procs["simulator"].wait(timeout=240)
                assert code == 0, procs["simulator"].read_log()[-3000:]
                for name in ("controller", "trajectory"):
                    assert procs[name].running(), procs[name].read_log()[-3000:]
                results = procs.stop_all()
            assert all(r.clean for r in results.values()), results
        finally:
            listener.close()
    return listener


@dataclass(frozen=True)
class GraphArrays:
    """What the lockstep graph published for steps ``0..steps-1``, as the headless
    :class:`~delta_experiment.headless.EpisodeRecord` holds it (one row per step)."""

    q: np.ndarray          # /joint_states position
    tau_drive: np.ndarray  # /joint_states effort: the drive torque (0x6077)
    tau: np.ndarray        # /effort_command effort
    plate: np.ndarray      # /platform_pose point


def graph_arrays(listener: TopicListener, steps: int, period_ns: int = 1_000_000
                 ) -> GraphArrays:
    """The listener's messages of steps ``0..steps-1`` by stamp (a missing step: KeyError)."""
    stamps = [k * period_ns for k in range(steps)]
    messages = listener.messages
    states, commands = messages[qos.JOINT_STATES], messages[qos.EFFORT_COMMAND]
    poses = messages[qos.PLATFORM_POSE]
    return GraphArrays(
        q=np.array([states[s].position for s in stamps]),
        tau_drive=np.array([states[s].effort for s in stamps]),
        tau=np.array([commands[s].effort for s in stamps]),
        plate=np.array([[poses[s].point.x, poses[s].point.y, poses[s].point.z]
                        for s in stamps]))


def assert_graph_equals_headless(graph: GraphArrays, record: Any) -> None:
    """The graph's run is the headless ``record`` bit for bit: positions, commands, drive
    torques and platform poses."""
    np.testing.assert_array_equal(graph.q, record.q)
    np.testing.assert_array_equal(graph.tau, record.tau)
    np.testing.assert_array_equal(graph.tau_drive, record.tau_drive)
    np.testing.assert_array_equal(graph.plate, record.plate)


def _proc_stat_fields(pid: int) -> list[str] | None:
    """The fields of /proc/<pid>/stat after the command name, None if the process is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def process_alive(pid: int) -> bool:
    """Running (not gone, and not a zombie waiting for a parent that does not reap)."""
    fields = _proc_stat_fields(pid)
    return fields is not None and fields[0] != "Z"


def children_of(pid: int) -> list[int]:
    """The processes whose parent is ``pid``."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            fields = _proc_stat_fields(int(entry.name))
            if fields is not None and int(fields[1]) == pid:
                found.append(int(entry.name))
    return found
