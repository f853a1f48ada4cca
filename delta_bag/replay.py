"""``delta_replay BAG``: republish a recorded bag with its recorded timing, like ``ros2 bag play``.

Every selected topic is published with its recorded type and the QoS its first publisher
offered, the serialized messages as recorded (no deserialize/serialize), each at
``start + (t_bag - t_first) / rate`` on the wall clock. Options: ``--rate`` (time factor),
``--loop``, ``--topics`` / ``--exclude``, ``--clock [HZ]`` (publish ``/clock`` from the bag
time, for nodes run with ``use_sim_time:=true``), ``--wait-for-subscribers SEC``,
``--delay SEC``, ``--start-offset SEC``.

Before anything is published the whole bag is read and checked (storage, definitions,
every message's CDR layout, message classes installed for rclpy): a broken bag is one
line on stderr and exit status 2, never a traceback, and never a half-played run.
SIGINT/SIGTERM stop the playback (exit 0). The ROS side is :mod:`delta_bag.replay_ros`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from delta_bag import topics as graph
from delta_bag.errors import (
    EXIT_BAD_INPUT,
    BagError,
    MissingTopicError,
    WrongTypeError,
    bad_input,
    one_line,
)
from delta_common.cdr import CdrError, MessageBlock, check_messages
from delta_common.stop import STOP

PROG = "delta_replay"
DEFAULT_CLOCK_HZ = 100.0



@dataclass
class Schedule:
    """What to publish, in order: message ``k`` is ``blocks[topic_of[k]]`` message
    ``index_of[k]`` at bag time ``times_ns[k]``."""

    topics: list[str]
    msgtypes: list[str]
    qos: list[list]
    blocks: list[MessageBlock]
    times_ns: np.ndarray
    topic_of: np.ndarray
    index_of: np.ndarray

    def __len__(self) -> int:
        return int(self.times_ns.size)


class _ArgumentError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise _ArgumentError(message)


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``delta_replay``."""
    parser = _Parser(prog=PROG, description="Republish a rosbag2 bag with its recorded timing.")
    parser.add_argument("bag", metavar="BAG", help="rosbag2 folder (or .mcap/.db3 file)")
    parser.add_argument("--rate", type=float, default=1.0, help="time factor (2 = twice as fast)")
    parser.add_argument("--loop", action="store_true", help="play again and again until stopped")
    parser.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    parser.add_argument("--exclude", nargs="+", metavar="TOPIC", default=[],
                        help="not these topics")
    parser.add_argument("--clock", nargs="?", type=float, const=DEFAULT_CLOCK_HZ, default=None,
                        metavar="HZ", help=f"publish /clock at HZ (default {DEFAULT_CLOCK_HZ:g})"
                        " from the bag time (the recorded /clock is then not replayed)")
    parser.add_argument("--start-offset", type=float, default=0.0, metavar="SEC",
                        help="skip the first SEC seconds of the bag")
    parser.add_argument("--delay", type=float, default=0.0, metavar="SEC",
                        help="wait SEC seconds before the first message")
    parser.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="SEC",
                        help="wait up to SEC s until every topic has a subscriber")
    parser.add_argument("--no-check", action="store_true",
                        help="skip the CDR check of every message (faster start)")
    parser.add_argument("--debug", action="store_true", help="tracebacks instead of one line")
    return parser


def load_schedule(args: argparse.Namespace) -> Schedule:
    """Open, check and order the bag; :class:`BagError` (one line) if it cannot be played."""
    from delta_bag.bagio import open_bag

    if not args.rate > 0 or not np.isfinite(args.rate):
        raise BagError(f"--rate must be a positive number, got {args.rate}")
    if args.clock is not None and not (args.clock > 0 and np.isfinite(args.clock)):
        raise BagError(f"--clock rate must be a positive number of Hz, got {args.clock}")
    for name in ("start_offset", "delay", "wait_for_subscribers"):
        value = getattr(args, name)
        if not (value >= 0 and np.isfinite(value)):
            raise BagError(f"--{name.replace('_', '-')} must be >= 0, got {value}")
    with open_bag(args.bag) as bag:
        available = list(bag.topics)
        wanted = list(args.topics) if args.topics else available
        for topic in wanted:
            if topic not in bag.topics:
                raise MissingTopicError(f"bag {bag.path} has no topic {topic} "
                                        f"(it has {', '.join(available) or 'none'})")
        wanted = [t for t in wanted if t not in set(args.exclude)]
        if args.clock is not None:
            wanted = [t for t in wanted if t != graph.CLOCK]
        for topic in wanted:
            bag.check_definition(topic)
        raw = bag.read_raw(wanted)
        selected = [t for t in wanted if len(raw[t])]
        if not selected:
            raise MissingTopicError(f"bag {bag.path} has no message to replay on "
                                    f"{', '.join(wanted) or 'the selected topics'}")
        if not args.no_check:
            for topic in selected:
                try:
                    check_messages(raw[topic].block, raw[topic].msgtype, bag.typestore)
                except CdrError as exc:
                    raise WrongTypeError(f"bag {bag.path}: topic {topic}: {exc}") from None
        times = np.concatenate([raw[t].timestamps for t in selected])
        topic_of = np.concatenate([np.full(len(raw[t]), i) for i, t in enumerate(selected)])
        index_of = np.concatenate([np.arange(len(raw[t])) for t in selected])
        order = np.lexsort((topic_of, times))
        times, topic_of, index_of = times[order], topic_of[order], index_of[order]
        if args.start_offset > 0:
            keep = times >= times[0] + round(args.start_offset * 1e9)
            times, topic_of, index_of = times[keep], topic_of[keep], index_of[keep]
            if not times.size:
                raise MissingTopicError(f"bag {bag.path}: nothing left after "
                                        f"--start-offset {args.start_offset}")
        return Schedule(
            topics=selected,
            msgtypes=[raw[t].msgtype for t in selected],
            qos=[bag.topics[t].qos for t in selected],
            blocks=[raw[t].block for t in selected],
            times_ns=times, topic_of=topic_of, index_of=index_of,
        )


def run(argv: Sequence[str] | None = None) -> int:
    """Check the bag, then play it; the exit status."""
    try:
        args = build_parser().parse_args(argv)
    except _ArgumentError as exc:
        print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        schedule = load_schedule(args)
        from delta_bag.ros_glue import message_class

        classes = [message_class(t) for t in schedule.msgtypes]
    except Exception as exc:  # never a traceback for bad input
        return bad_input(PROG, f"replay {args.bag}", exc, args.debug)
    from delta_bag.replay_ros import play

    return play(schedule, classes, args)


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``delta_replay`` (stop signals are caught from the start: the
    process's stop state, :data:`delta_common.stop.STOP`)."""
    with STOP.caught(restore=argv is not None):  # from Python (tests): handlers given back
        code = run(list(sys.argv[1:]) if argv is None else list(argv))
    if argv is None:
        sys.exit(code)
    return code


if __name__ == "__main__":
    main()
