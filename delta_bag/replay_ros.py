"""The rclpy part of ``delta_replay`` (entry point and bag checks: :mod:`delta_bag.replay`).

One publisher per topic with the recorded QoS; raw publishing (``publish(bytes)``) of the
recorded CDR messages; wall-clock pacing with ``time.sleep`` in slices of at most
:data:`SLICE_S` (so a stop signal or a ``/clock`` tick is never late by more than that).
Stop signals only set the process's stop state (rclpy's own handlers are not installed).
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import rclpy
from builtin_interfaces.msg import Time
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock

from delta_bag import topics as graph
from delta_bag.errors import EXIT_BAD_INPUT, one_line
from delta_bag.replay import PROG, Schedule
from delta_bag.ros_glue import qos_from_bag
from delta_common.config import use_default_fastdds_profile
from delta_common.qos import clock_qos
from delta_common.stop import STOP
from delta_common.timebase import split_stamp

#: Longest sleep between two looks at the stop flag and the clock, seconds.
SLICE_S = 0.02


def _clock_msg(stamp_ns: int) -> Clock:
    sec, nanosec = split_stamp(stamp_ns)
    return Clock(clock=Time(sec=sec, nanosec=nanosec))


def _wait_subscribers(publishers: list[Any], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not STOP.requested:
        if all(p.get_subscription_count() > 0 for p in publishers):
            time.sleep(0.3)  # let the subscribers match these writers too
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return False


def _play_once(schedule: Schedule, pubs: list[Any], clock_pub: Any, clock_period_ns: int,
               rate: float) -> int:
    """One pass over the schedule; the number of messages published."""
    times = schedule.times_ns
    first = int(times[0])
    start = time.monotonic()
    next_clock = first
    published = 0
    blocks = schedule.blocks
    topic_of = schedule.topic_of.tolist()
    index_of = schedule.index_of.tolist()
    for k, t_ns in enumerate(times.tolist()):
        due = start + (t_ns - first) / 1e9 / rate
        while True:
            if STOP.requested:
                return published
            now = time.monotonic()
            if clock_pub is not None:
                bag_now = min(t_ns, first + int((now - start) * rate * 1e9))
                if bag_now >= next_clock:
                    clock_pub.publish(_clock_msg(bag_now))
                    next_clock = bag_now + clock_period_ns
            if now >= due:
                break
            time.sleep(min(SLICE_S, due - now))
        w = topic_of[k]
        pubs[w].publish(blocks[w].message(index_of[k]))
        published += 1
    if clock_pub is not None:
        clock_pub.publish(_clock_msg(int(times[-1])))
    return published


def play(schedule: Schedule, classes: list[Any], args: argparse.Namespace) -> int:
    """Publish ``schedule``; the exit status (0 when done or stopped)."""
    STOP.install()
    use_default_fastdds_profile()
    try:
        rclpy.init(args=[PROG], signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        print(f"{PROG}: error: cannot start ROS: {one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    node = None
    try:
        node = rclpy.create_node("delta_replay")
        pubs = [node.create_publisher(cls, topic, qos_from_bag(qos))
                for cls, topic, qos in zip(classes, schedule.topics, schedule.qos, strict=True)]
        clock_pub = None
        clock_period_ns = 0
        if args.clock is not None:
            clock_pub = node.create_publisher(Clock, graph.CLOCK, clock_qos())
            clock_period_ns = max(1, round(1e9 / args.clock))
        if args.wait_for_subscribers > 0 and not _wait_subscribers(
            pubs + ([clock_pub] if clock_pub else []), args.wait_for_subscribers
        ) and not STOP.requested:
            node.get_logger().warning("not every topic has a subscriber; playing anyway")
        end = time.monotonic() + args.delay
        while time.monotonic() < end and not STOP.requested:
            time.sleep(min(SLICE_S, max(0.0, end - time.monotonic())))
        total = passes = 0
        started = time.monotonic()
        while not STOP.requested:
            total += _play_once(schedule, pubs, clock_pub, clock_period_ns, args.rate)
            passes += 1
            if not args.loop:
                break
        elapsed = time.monotonic() - started
        print(f"{PROG}: published {total} messages on {len(pubs)} topics in {elapsed:.3f} s "
              f"({passes} pass{'es' if passes != 1 else ''})", flush=True)
        time.sleep(0.2)  # let reliable writers deliver their last samples
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
