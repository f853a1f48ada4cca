"""``delta_recorder``: record the graph's topics into a rosbag2 bag (MCAP or sqlite3).

The serialized messages go into the bag untouched (raw subscriptions, no deserialize /
serialize round trip), through :class:`delta_bag.recorder.BagRecorder` (writer thread,
periodic flush); the rclpy shell is :mod:`delta_bag.recorder_ros`.

Parameters (read-only; ``--ros-args -p name:=value``):

``bag_path``
    Bag folder to create (never overwritten); default ``delta_bag_<UTC date-time>``.
``storage``
    ``mcap`` (default) or ``sqlite3``.
``topics``
    Topics to record; default every topic of ARCHITECTURE.md, the visual ones included
    (``/robot_markers``, ``/robot_description``, ``/tracking_error``: every bag shows the
    robot). ``/robot_description`` is taken with a transient-local reader, so the URDF
    published once before the recorder started is recorded too.
``topic_types``
    ``/topic=pkg/msg/Type`` entries; a topic without one takes the type of the
    ARCHITECTURE table, or else the type its publishers advertise on the graph (polled).
``flush_interval``
    Seconds between two flushes; bounds what a SIGKILL can lose (docs/rosbags.md).
``queue_depth``
    History depth of each subscription (keep last): how far the loop may fall behind.
``poll_period``
    Seconds between two takes (default 0.01): the loop sleeps, then takes every waiting
    message at once; 0 wakes it for each message (2-3x the CPU, docs/benchmarks.md).
``realtime_priority``
    SCHED_FIFO priority of the process (0, the default: normal scheduling); see
    docs/executor.md.
``graph_poll_period``
    Seconds between two looks at the graph (types of topics not known yet; best-effort
    publishers, which need a best-effort subscription).
``scenario``, ``law``
    Written into the bag's ``custom_data`` (``delta_analyze`` titles its figures with them).

SIGINT or SIGTERM at any time: the subscriptions are dropped, the queue is drained and the
bag closed with everything taken so far. Exit status 0 on a clean stop, 2 for a bad
parameter or a bag that cannot be created (exists, unwritable folder), 1 if writing failed
(e.g. disk full); each failure is one line on stderr.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from delta_common.stop import STOP


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``delta_recorder``.

    The process's stop state is installed before rclpy is even imported, so SIGINT or
    SIGTERM at any moment of the start-up ends the process cleanly (exit 0, no traceback).
    """
    with STOP.caught(restore=argv is not None):  # from Python (tests): handlers given back
        from delta_bag.recorder_ros import run

        return run(list(sys.argv if argv is None else argv))


if __name__ == "__main__":
    sys.exit(main())
