"""Helpers of the tests that start the node graph as real processes over DDS."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Iterable
from typing import Any

import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState

from delta_common import qos
from delta_common.messages import header_stamp_ns
from delta_experiment.graph import node_argv

__all__ = ["PY", "STATE_TOPICS", "SpinningNode", "TopicListener", "node_argv"]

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
