"""Synthetic 1 kHz traffic on the graph's topics, for the recorder's tests and benchmark.

``python test/support/traffic.py --duration 60 --mode realtime`` publishes, at every step k
(period 1 ms), one message on each selected topic whose header stamp (or ``/clock``
time, or ``/controller/state`` data[0]) encodes k, so that a bag can be checked message
by message for gaps. It waits until every publisher is matched by a subscriber before
step 0, and prints ``{"published": {topic: count}, ...}`` as one JSON line at the end.

Modes: ``realtime`` paces steps on the wall clock (late steps are published at once, so
the count is exact); ``lockstep`` publishes ``/clock`` stamped t_k first and then the
step's messages, as fast as it can (or ``--rate-factor`` times real time), like the
simulator in lockstep. SIGINT/SIGTERM end it early (the counts are still printed).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any

import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from delta_bag import topics as graph

PERIOD_NS = 1_000_000


def stamp(k: int) -> Time:
    """Stamp of step k (k ms)."""
    sec, nanosec = divmod(k * PERIOD_NS, 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def step_of(sec: int, nanosec: int) -> int:
    """Inverse of :func:`stamp`."""
    return (sec * 1_000_000_000 + nanosec) // PERIOD_NS


class Traffic(Node):
    """One publisher per topic; :meth:`publish_step` publishes step k on all of them."""

    def __init__(self, topics: Sequence[str], best_effort: bool = False, depth: int = 10) -> None:
        super().__init__("delta_traffic")
        qos = QoSProfile(depth=depth)
        if best_effort:
            qos.reliability = ReliabilityPolicy.BEST_EFFORT
        classes = {
            graph.JOINT_STATES: JointState,
            graph.EFFORT_COMMAND: JointState,
            graph.REFERENCE: JointTrajectory,
            graph.CONTROLLER_STATE: Float64MultiArray,
            graph.PLATFORM_POSE: PointStamped,
            graph.REFERENCE_POSE: PointStamped,
            graph.DIAGNOSTICS: DiagnosticArray,
            graph.CLOCK: Clock,
        }
        unknown = [t for t in topics if t not in classes]
        if unknown:
            raise SystemExit(f"traffic: no synthetic message for {unknown}")
        self.topics = list(topics)
        self.pubs = {t: self.create_publisher(classes[t], t, qos) for t in self.topics}
        self.counts = dict.fromkeys(self.topics, 0)
        names = list(graph.JOINT_NAMES)
        self.joint_state = JointState(name=names, position=[0.0] * 3, velocity=[0.0] * 3,
                                      effort=[0.0] * 3)
        self.effort = JointState(name=names, effort=[0.0] * 3)
        self.reference = JointTrajectory(joint_names=names, points=[JointTrajectoryPoint(
            positions=[0.0] * 3, velocities=[0.0] * 3, accelerations=[0.0] * 3)])
        self.state = Float64MultiArray(data=[0.0] * 10)
        self.pose = PointStamped()
        self.diag = DiagnosticArray(status=[DiagnosticStatus(name="traffic", message="ok")])
        self.clock_msg = Clock()

    def matched(self) -> bool:
        """Every publisher has at least one subscriber."""
        return all(p.get_subscription_count() > 0 for p in self.pubs.values())

    def publish_step(self, k: int) -> None:
        """Publish step ``k`` on every topic (``/clock`` first)."""
        t = stamp(k)
        pubs = self.pubs
        for topic in self.topics:
            msg: Any
            if topic == graph.CLOCK:
                self.clock_msg.clock = t
                msg = self.clock_msg
            elif topic == graph.JOINT_STATES:
                msg = self.joint_state
                msg.header.stamp = t
                msg.position[0] = k * 1e-3
            elif topic == graph.EFFORT_COMMAND:
                msg = self.effort
                msg.header.stamp = t
            elif topic == graph.REFERENCE:
                msg = self.reference
                msg.header.stamp = t
            elif topic == graph.CONTROLLER_STATE:
                msg = self.state
                msg.data[0] = float(k)
            elif topic == graph.DIAGNOSTICS:
                msg = self.diag
                msg.header.stamp = t
            else:
                msg = self.pose
                msg.header.stamp = t
            pubs[topic].publish(msg)
            self.counts[topic] += 1


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of the traffic generator."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=5.0, help="seconds of traffic")
    parser.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument("--rate-factor", type=float, default=0.0,
                        help="lockstep: times real time (0 = as fast as possible)")
    parser.add_argument("--topics", nargs="*", default=None, help="default: all graph topics")
    parser.add_argument("--wait-subscribers", type=float, default=20.0,
                        help="seconds to wait for every publisher to be matched")
    parser.add_argument("--settle", type=float, default=0.3,
                        help="seconds between matching and step 0")
    parser.add_argument("--best-effort", action="store_true")
    parser.add_argument("--depth", type=int, default=10,
                        help="publisher history depth (the graph's default: 10)")
    parser.add_argument("--linger", type=float, default=0.5,
                        help="seconds to keep publishers alive after the last step")
    args = parser.parse_args(argv)
    topics = args.topics or [t for t in graph.GRAPH_TOPICS if t != graph.DIAGNOSTICS]
    if args.mode == "lockstep" and graph.CLOCK in topics:
        topics = [graph.CLOCK] + [t for t in topics if t != graph.CLOCK]
    stop = {"flag": False}

    def on_signal(_signum: int, _frame: object) -> None:
        stop["flag"] = True

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = Traffic(topics, best_effort=args.best_effort, depth=args.depth)
    deadline = time.monotonic() + args.wait_subscribers
    while not node.matched() and time.monotonic() < deadline and not stop["flag"]:
        time.sleep(0.02)
    ready = node.matched()
    if ready:
        time.sleep(args.settle)  # let the subscribers match this writer too
    steps = round(args.duration * 1000)
    start = time.monotonic()
    late_max = 0.0
    k = 0
    if ready:
        while k < steps and not stop["flag"]:
            if args.mode == "realtime":
                due = start + k * 1e-3
            else:
                due = start + k * 1e-3 / args.rate_factor if args.rate_factor > 0 else 0.0
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            else:
                late_max = max(late_max, now - due)
            node.publish_step(k)
            k += 1
    elapsed = time.monotonic() - start
    time.sleep(args.linger)
    print(json.dumps({"published": node.counts, "steps": k, "matched": ready,
                      "elapsed_s": round(elapsed, 3), "late_max_s": round(late_max, 4)}),
          flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0 if ready else 3


if __name__ == "__main__":
    sys.exit(main())
