"""A rogue publisher for the flood test (issue 13): ``python test/rogue_flood.py TOPIC RATE
SECONDS [PRIORITY]`` publishes well-formed, finite messages with wrong stamps on TOPIC
(``/effort_command`` or ``/joint_states``) at RATE messages/s for SECONDS, after waiting
for the topic's readers, and prints one JSON line ``{"sent", "seconds", "rate",
"start_ns", "end_ns"}`` (wall clock of the first and after the last message, the clock of
DDS source timestamps).

The messages are in the graph's own CDR layout (decoded in place by the nodes: the
cheapest path for a reader, so the flood is as dense as it can be); their stamps are far
in the past or in the future of the plant (alternately), so every one must be rejected.
PRIORITY > 0 runs it under SCHED_FIFO (below the graph's) so that it reaches RATE on a
loaded machine.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time


def main(argv: list[str]) -> int:
    topic, rate, seconds = argv[0], float(argv[1]), float(argv[2])
    priority = int(argv[3]) if len(argv) > 3 else 0
    if priority > 0:
        with contextlib.suppress(PermissionError, OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    import rclpy
    from sensor_msgs.msg import JointState

    from delta_common import qos
    from delta_common.messages import effort_command_codec, joint_states_codec

    rclpy.init()
    node = rclpy.create_node("rogue_flood")
    pub = node.create_publisher(JointState, topic, qos.data_qos())
    if topic == qos.EFFORT_COMMAND:
        layout, values = effort_command_codec().layout, [0.5, -0.5, 0.5]
    else:
        layout, values = joint_states_codec().layout, [1.2, 1.2, 1.2, 0.0, 0.0, 0.0,
                                                       0.0, 0.0, 0.0]
    # Past (stale) and future stamps: 1000 s ahead, or 0.5 s after the epoch.
    stamps = (1_000 * 10**9, 500 * 10**6)
    messages = [layout.pack(values, stamp) for stamp in stamps]
    deadline = time.monotonic() + 60.0
    while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
        time.sleep(0.01)
    # Each message at its due time start + n / RATE; no busy wait (short sleeps hold under
    # SCHED_FIFO; a late wake-up sends the overdue messages at once).
    sent = 0
    start_ns = time.time_ns()  # the clock of DDS source timestamps
    start = time.perf_counter()
    while True:
        now = time.perf_counter()
        if now - start >= seconds:
            break
        due = int((now - start) * rate) + 1
        while sent < due:
            pub.publish(messages[sent & 1])
            sent += 1
        time.sleep(max(0.0, start + due / rate - time.perf_counter()))
    elapsed = time.perf_counter() - start
    print(json.dumps({"sent": sent, "seconds": elapsed, "rate": sent / elapsed,
                      "start_ns": start_ns, "end_ns": time.time_ns()}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
