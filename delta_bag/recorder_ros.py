"""The rclpy part of ``delta_recorder`` (entry point: :mod:`delta_bag.recorder_node`).

A thin rclpy shell around :class:`delta_bag.recorder.BagRecorder`. One raw subscription
per topic (the loop takes the serialized CDR bytes, which go to the bag untouched), taken
by a :class:`delta_common.fast_loop.FastLoop` (one wait set, no executor: the cheapest way to
take ~7000 messages/s in Python). The loop does not wake for each message: it sleeps
``poll_period`` (10 ms) and then takes everything DDS holds, in batches of ~10 messages per
topic at 1 kHz. Waking per message cost the recorder 430-480 µs of CPU per lockstep step,
polling 100-200 µs, with the same bag (docs/benchmarks.md); ``poll_period:=0`` restores
waking per message. The subscriptions' history (``queue_depth``, 10 s at 1 kHz) holds far
more than one poll period.

Bag timestamp = receive time: the DDS reception timestamp of each sample (system clock),
or with ``use_sim_time:=true`` the ``/clock`` time that was current when the sample
arrived (the latest ``/clock`` sample received before it, by reception timestamps; so the
batching does not blur a step's messages into one time). The offered QoS of each topic's
publishers goes into the bag metadata.

One bag per episode from a recorder that stays up: ``~/next_bag`` (``std_srvs/srv/Trigger``)
takes every waiting message into the bag being written, closes it, and opens the next at
the ``bag_path`` parameter as it is then (with the ``scenario`` and ``law`` metadata as they
are then; set them first). The last message of each latched topic (``/robot_description``)
is written again at the start of the new bag, so every bag has it, as a bag of a recorder
started anew would.

Parameters and exit statuses: see :mod:`delta_bag.recorder_node`.
"""

from __future__ import annotations

import bisect
import contextlib
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger

from delta_bag import topics as graph
from delta_bag.errors import (
    EXIT_BAD_INPUT,
    EXIT_RECORD_FAILED,
    BagError,
    RecorderError,
)
from delta_bag.recorder import DEFAULT_FLUSH_INTERVAL_S, STORAGE_PLUGINS, BagRecorder
from delta_bag.ros_glue import message_class, qos_to_bag, subscription_qos
from delta_common import cooperative
from delta_common.cdr import stamp_ns
from delta_common.cooperative import pause
from delta_common.fast_loop import FastLoop
from delta_common.node_main import RosSession, run_node
from delta_common.qos import LATCHED_TOPICS
from delta_common.realtime import REALTIME_PRIORITY_PARAM, apply_realtime_priority
from delta_common.ros_params import (
    ParamKind,
    ParamSpec,
    declare_parameters,
)
from delta_common.stop import STOP, StopRequested

NODE_NAME = "delta_recorder"
DIAGNOSTICS_PERIOD_S = 1.0
#: Composed (``delta_compose``): the recorder lets the other loops run after every so many
#: messages it takes (a take and its bookkeeping: ~5 µs each).
COMPOSED_YIELD_EVERY = 8
#: Composed: the bag's chunk is also closed every so many messages (each flush is ~0.35 ms
#: of Python per 1,000 messages on the loop's thread; BagRecorder's ``flush_every``).
COMPOSED_FLUSH_EVERY = 500
#: Longest wait of the loop, seconds (graph polls and diagnostics are served between).
LOOP_WAIT_S = 0.05
#: Default seconds between two takes (docs/benchmarks.md, "polling_recorder").
DEFAULT_POLL_PERIOD_S = 0.01


def parse_topic_types(entries: Sequence[str]) -> dict[str, str]:
    """``["/a=pkg/msg/T", ...]`` -> ``{"/a": "pkg/msg/T"}``; :class:`RecorderError` if bad."""
    types: dict[str, str] = {}
    for entry in entries:
        topic, sep, msgtype = entry.partition("=")
        if not sep or not topic.strip() or msgtype.strip().count("/") != 2:
            raise RecorderError(f"'{entry}' is not of the form /topic=pkg/msg/Type")
        types[topic.strip()] = msgtype.strip()
    return types


def _check_topic_types(entries: list[str]) -> str | None:
    try:
        parse_topic_types(entries)
    except RecorderError as exc:
        return str(exc)
    return None


RECORDER_PARAMS = (
    REALTIME_PRIORITY_PARAM,
    ParamSpec("bag_path", "", "bag folder to create (never overwritten); '' = "
              "delta_bag_<UTC date-time>; read again by ~/next_bag"),
    ParamSpec("storage", "mcap", "rosbag2 storage plugin", choices=tuple(STORAGE_PLUGINS),
              read_only=True),
    ParamSpec("topics", list(graph.RECORDED_TOPICS), "topics to record", read_only=True),
    ParamSpec("topic_types", [], "'/topic=pkg/msg/Type' entries for topics not in "
              "ARCHITECTURE.md (else taken from the graph)", kind=ParamKind.STR_ARRAY,
              read_only=True, check=_check_topic_types),
    ParamSpec("flush_interval", DEFAULT_FLUSH_INTERVAL_S, "seconds between two flushes "
              "(bounds the loss on SIGKILL)", range=(0.01, 60.0), unit="s", read_only=True),
    ParamSpec("queue_depth", 10000, "history depth of each subscription (10 s at 1 kHz)",
              range=(1, 100_000),
              read_only=True),
    ParamSpec("poll_period", DEFAULT_POLL_PERIOD_S, "seconds between two takes of every "
              "waiting message (0: wake for each message; more CPU)", range=(0.0, 0.5),
              unit="s", read_only=True),
    ParamSpec("graph_poll_period", 0.5, "seconds between two graph polls",
              range=(0.05, 60.0), unit="s", read_only=True),
    ParamSpec("scenario", "", "scenario name written into the bag metadata (read again by "
              "~/next_bag)"),
    ParamSpec("law", "", "control law name written into the bag metadata (read again by "
              "~/next_bag)"),
)


def default_bag_path() -> Path:
    """``delta_bag_<UTC date-time>`` in the current folder."""
    return Path(time.strftime("delta_bag_%Y%m%d-%H%M%S", time.gmtime()))


class TopicTap:
    """One recorded topic: its raw subscription and what is known of it."""

    def __init__(self, name: str, msgtype: str | None) -> None:
        self.name = name
        self.msgtype = msgtype
        self.subscription: Any = None
        self.best_effort = False
        self.latched = name in LATCHED_TOPICS  # published once: transient local reader
        self.transient_local = False
        self.added = False
        self.record = True
        self.publishers_seen = -1  # publisher count at the last look at their QoS
        #: Latched topics: the last message (written again into every new bag).
        self.last: bytes | None = None


class Recorder:
    """The recorder node's state and loop (created inside :func:`run_node`)."""

    def __init__(self, session: RosSession) -> None:
        self.node = session.create_node(NODE_NAME)
        params = declare_parameters(self.node, RECORDER_PARAMS)
        apply_realtime_priority(self.node, params.realtime_priority)
        overrides = parse_topic_types(params.topic_types)
        wanted = [self.node.resolve_topic_name(t) for t in params.topics]
        if not wanted:
            raise RecorderError("parameter 'topics': no topic to record")
        self.taps = {
            t: TopicTap(t, overrides.get(t, graph.RECORDED_TOPICS.get(t))) for t in wanted
        }
        self.use_sim_time = bool(self.node.get_parameter("use_sim_time").value)
        if self.use_sim_time and graph.CLOCK not in self.taps:
            clock_tap = TopicTap(graph.CLOCK, graph.CLOCK_TYPE)
            clock_tap.record = False
            self.taps[graph.CLOCK] = clock_tap
        self.sim_time_ns = 0
        #: This batch's /clock samples: reception timestamps and their sim times (ns).
        self._clock_received: list[int] = []
        self._clock_sim: list[int] = []
        self._batch_start_sim_ns = 0
        self.take_period_s = float(params.poll_period)
        self.queue_depth = int(params.queue_depth)
        self.poll_period_s = float(params.graph_poll_period)
        self._recheck_turn = 0  # poll_graph: the tap whose QoS is read again in any case
        self.storage = params.storage
        self.flush_interval_s = float(params.flush_interval)
        #: In a composed process (delta_compose): on the loops' one thread.
        self.composed = cooperative.current() is not None
        self.recorder = self._new_bag()
        self.loop = FastLoop(self.node)
        self.diagnostics = self.node.create_publisher(DiagnosticArray, graph.DIAGNOSTICS, 10)
        self.closed = False
        self.close_status = 0
        self.order: list[tuple[TopicTap, Any]] = []
        self.max_burst = 0
        self.recorder.open()
        session.on_close(self.close)
        self.next_bag_service = self.loop.create_service(Trigger, "~/next_bag", self._on_next_bag)
        self.node.get_logger().info(f"recording into {self.recorder.path} ({params.storage})")

    def _new_bag(self) -> BagRecorder:
        """A bag writer at the ``bag_path`` parameter, with the metadata parameters."""
        value = self.node.get_parameter
        custom = {graph.META_ROBOT: graph.ROBOT_ID}
        if value("scenario").value:
            custom[graph.META_SCENARIO] = value("scenario").value
        if value("law").value:
            custom[graph.META_LAW] = value("law").value
        path = value("bag_path").value
        # Composed with other nodes on one thread (delta_compose): write in this loop, no
        # writer thread (BagRecorder, threaded=False).
        return BagRecorder(Path(path) if path else default_bag_path(), storage=self.storage,
                           flush_interval_s=self.flush_interval_s, custom_data=custom,
                           threaded=not self.composed,
                           flush_every=COMPOSED_FLUSH_EVERY if self.composed else None)

    def _on_next_bag(self, _request: Trigger.Request, response: Trigger.Response) -> Any:
        """Close the bag with everything waiting; open the next (see the module doc)."""
        try:
            following = self._new_bag()
            following.open()
        except BagError as exc:  # exists, unwritable folder
            response.success = False
            response.message = f"next bag not opened, still recording into " \
                               f"{self.recorder.path}: {exc}"
            return response
        self.take_all(self.order)
        status, line = self._close_bag()
        print(line, flush=True)
        self.recorder = following
        self.max_burst = 0
        # The latched messages again, stamped as a recorder started now would receive them.
        now = 0 if self.use_sim_time else time.time_ns()
        for tap in self.taps.values():
            tap.added = False
            if tap.last is not None and tap.record and tap.msgtype is not None:
                self._add(tap)
                self.recorder.write(tap.name, now, tap.last)
        self.node.get_logger().info(f"recording into {self.recorder.path} ({self.storage})")
        response.success = status == 0
        response.message = line if status == 0 else f"previous bag: {line}"
        return response

    # -- graph ------------------------------------------------------------------------------
    def _offered(self, topic: str) -> list[QoSProfile]:
        return [info.qos_profile for info in self.node.get_publishers_info_by_topic(topic)]

    def _subscribe(self, tap: TopicTap, offered: list[QoSProfile]) -> None:
        assert tap.msgtype is not None
        qos = subscription_qos(offered, self.queue_depth, latched=tap.latched)
        if tap.subscription is not None:
            # A FastLoop cannot drop one subscription: keep the old one, it gets nothing
            # from the new (best-effort or volatile) publisher anyway (and its messages are
            # still taken).
            self.node.get_logger().warning(f"{tap.name}: adding a "
                                           f"{qos.reliability.name.lower()} "
                                           f"{qos.durability.name.lower()} subscription")
        tap.subscription = self.loop.create_subscription(
            message_class(tap.msgtype), tap.name, qos, raw=True
        )
        tap.best_effort = qos.reliability == ReliabilityPolicy.BEST_EFFORT
        tap.transient_local = qos.durability == DurabilityPolicy.TRANSIENT_LOCAL

    def poll_graph(self) -> None:
        """Subscribe to topics whose type became known; adapt to best-effort or volatile
        publishers that join a subscribed topic.

        Cheap when nothing changed: it runs every ``graph_poll_period``, and in a composed
        process (``delta_compose``) on the loop's one thread. A subscribed topic's offered
        QoS is read again only when its publisher count changed, and for one more topic
        per poll in turn (a publisher that replaced another between two polls leaves the
        count as it was). Reading every topic's QoS at each poll cost 0.4-0.7 ms, which
        made a composed realtime graph miss one or two cycles every 0.5 s (22-36 per
        10,000, docs/benchmarks.md)."""
        advertised: dict[str, list[str]] | None = None
        taps = list(self.taps.values())
        in_turn = taps[self._recheck_turn % len(taps)] if taps else None
        self._recheck_turn += 1
        for tap in taps:
            if tap.msgtype is None:
                if advertised is None:
                    advertised = dict(self.node.get_topic_names_and_types())
                types = advertised.get(tap.name)
                if not types:
                    continue
                tap.msgtype = types[0]
                self.node.get_logger().info(f"{tap.name}: type {tap.msgtype} from the graph")
            if tap.subscription is None:
                tap.publishers_seen = self.node.count_publishers(tap.name)
                self._subscribe(tap, self._offered(tap.name))
            elif not tap.best_effort or tap.transient_local:
                count = self.node.count_publishers(tap.name)
                if count == tap.publishers_seen and tap is not in_turn:
                    continue
                tap.publishers_seen = count
                offered = self._offered(tap.name)
                best_effort = not tap.best_effort and any(
                    p.reliability == ReliabilityPolicy.BEST_EFFORT for p in offered)
                # A transient-local reader does not match a volatile writer.
                volatile = tap.transient_local and any(
                    p.durability == DurabilityPolicy.VOLATILE for p in offered)
                if best_effort or volatile:
                    self._subscribe(tap, offered)

    # -- recording --------------------------------------------------------------------------
    def _add(self, tap: TopicTap) -> None:
        assert tap.msgtype is not None
        offered = [qos_to_bag(p) for p in self._offered(tap.name)]
        self.recorder.add_topic(tap.name, tap.msgtype, offered)
        tap.added = True

    def _sim_time_at(self, received_ns: int) -> int:
        """The ``/clock`` time current at ``received_ns``: that of the latest ``/clock``
        sample of this batch received no later, else the last one of earlier batches."""
        i = bisect.bisect_right(self._clock_received, received_ns)
        return self._clock_sim[i - 1] if i else self._batch_start_sim_ns

    def take_all(self, order: list[tuple[TopicTap, Any]], yield_every: int = 0) -> int:
        """Take every waiting message of every subscription; ``/clock`` comes first. The
        batch goes to the bag writer at once (one wake-up of its thread per poll).

        ``yield_every`` > 0 (composed, :data:`COMPOSED_YIELD_EVERY`): let the process's other
        loops run after every so many messages and before the batch is written, so that a
        batch (60-70 messages, ~0.4 ms, every ``poll_period``) never holds the 1 kHz loop
        for longer than a few of them."""
        taken = 0
        take = self.loop.take_with_info
        batch: list[tuple[str, int, bytes]] = []
        write = batch.append
        sim = self.use_sim_time
        self._batch_start_sim_ns = self.sim_time_ns
        clock_received, clock_sim = self._clock_received, self._clock_sim
        clock_received.clear()
        clock_sim.clear()
        for tap, sub in order:
            is_clock = tap.name == graph.CLOCK
            while True:
                got = take(sub)
                if got is None:
                    break
                data, info = got
                taken += 1
                if yield_every and taken % yield_every == 0:
                    pause(0.0)
                received = info["received_timestamp"] or time.time_ns()
                if is_clock and sim and len(data) >= 12:
                    self.sim_time_ns = stamp_ns(data)
                    if clock_received and received < clock_received[-1]:
                        received = clock_received[-1]  # keep the list sorted
                    clock_received.append(received)
                    clock_sim.append(self.sim_time_ns)
                if not tap.record:
                    continue
                if not tap.added:
                    self._add(tap)
                stamp = (self.sim_time_ns if is_clock else self._sim_time_at(received)) \
                    if sim else received
                write((tap.name, stamp, data))
                if tap.latched:
                    tap.last = data
        if yield_every and batch:
            pause(0.0)
        self.recorder.write_batch(batch)
        return taken

    def run(self) -> None:
        """Record until a stop signal or a write error."""
        self.poll_graph()
        next_poll = time.monotonic() + self.poll_period_s
        next_diag = time.monotonic() + DIAGNOSTICS_PERIOD_S
        subs_seen = -1
        yield_every = COMPOSED_YIELD_EVERY if self.composed else 0
        try:
            while self.recorder.error is None:
                subs = self.loop.subscriptions
                if len(subs) != subs_seen:
                    by_sub = {id(t.subscription): t for t in self.taps.values()}
                    self.order = sorted(
                        ((by_sub.get(id(s)) or self._tap_of(s), s) for s in subs),
                        key=lambda pair: pair[0].name != graph.CLOCK,
                    )
                    subs_seen = len(subs)
                if self.take_period_s > 0.0:
                    pause(self.take_period_s)  # a stop signal ends the loop after it
                    self.loop.wait(0.0)  # raises StopRequested after a stop signal
                else:
                    self.loop.wait(LOOP_WAIT_S)
                taken = self.take_all(self.order, yield_every)
                if taken > self.max_burst:
                    self.max_burst = taken
                now = time.monotonic()
                if yield_every and (now >= next_poll or now >= next_diag):
                    pause(0.0)
                if now >= next_poll:
                    self.poll_graph()
                    next_poll = now + self.poll_period_s
                if now >= next_diag:
                    self.publish_diagnostics()
                    next_diag = now + DIAGNOSTICS_PERIOD_S
        except StopRequested:
            pass

    def _tap_of(self, sub: Any) -> TopicTap:
        return next(t for t in self.taps.values() if t.name == sub.topic_name)

    def publish_diagnostics(self) -> None:
        """Counts, queue length and errors on ``/diagnostics``, once a second."""
        stats = self.recorder.stats
        error = self.recorder.error
        status = DiagnosticStatus(name=NODE_NAME, hardware_id=str(self.recorder.path))
        status.level = DiagnosticStatus.ERROR if error else DiagnosticStatus.OK
        status.message = str(error) if error else "recording"
        values = {
            "received": sum(stats.received.values()),
            "written": sum(stats.written.values()),
            "queue_length": self.recorder.queue_length(),
            "max_batch": stats.max_queue_length,
            "flushes": stats.flushes,
        }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.node.get_clock().now().to_msg()
        with contextlib.suppress(Exception):  # context may be shutting down
            self.diagnostics.publish(msg)

    def _close_bag(self, why: str = "") -> tuple[int, str]:
        """Close the bag being written (every recorded topic listed, messages or not);
        ``(0, summary line)`` or ``(EXIT_RECORD_FAILED, error line)``."""
        for tap in self.taps.values():
            if tap.record and not tap.added and tap.msgtype is not None:
                with contextlib.suppress(Exception):
                    self._add(tap)
        try:
            stats = self.recorder.close()
        except RecorderError as exc:
            return EXIT_RECORD_FAILED, f"{NODE_NAME}: error: {exc}"
        written = ", ".join(f"{t}={n}" for t, n in sorted(stats.written.items()))
        return 0, (f"{NODE_NAME}: closed {self.recorder.path}{why}: {stats.total_written()} "
                   f"messages ({written}); largest burst taken at once: {self.max_burst}")

    def close(self) -> int:
        """Close the bag with everything taken (also after a stop signal); idempotent.

        Returns 0, or :data:`EXIT_RECORD_FAILED` after printing the write error (one line).
        """
        if self.closed:
            return self.close_status
        self.closed = True
        with contextlib.suppress(Exception):  # what DDS holds already is "received" too
            self.take_all(self.order)
        with contextlib.suppress(Exception):
            self.loop.close()
        signum = STOP.signal
        status, line = self._close_bag(f" on signal {signum}" if signum is not None else "")
        if status != 0:
            print(line, file=sys.stderr, flush=True)
            self.close_status = status
            return status
        print(line, flush=True)
        return 0


def record(session: RosSession) -> int:
    """The recorder node's body (:func:`delta_common.node_main.run_node`, ``delta_compose``)."""
    if STOP.requested:
        return 0  # stopped during start-up: no bag to create
    try:
        recorder = Recorder(session)
    except BagError as exc:  # bag exists, unwritable folder, bad topic_types
        print(f"{NODE_NAME}: error: {exc}", file=sys.stderr, flush=True)
        return EXIT_BAD_INPUT
    try:
        recorder.run()
    finally:
        status = recorder.close()
    return status


def run(args: Sequence[str]) -> int:
    """Run the recorder with ROS arguments ``args``; the exit status.

    Stop signals only set the process's stop state (:data:`delta_common.stop.STOP`), which
    the loop checks at least every ``LOOP_WAIT_S``; rclpy's own signal handlers are not
    installed, so nothing shuts the ROS context down under the loop's feet while it takes
    messages or closes the bag (that race crashed the process in tests).
    """
    return run_node(NODE_NAME, record, args)
