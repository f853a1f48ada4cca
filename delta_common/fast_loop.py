"""The 1 kHz loop of a node: one rclpy wait set, no executor. Uses rclpy.

The choice (measured by delta_bench/transport.py, docs/executor.md): the hot loop of a
1 kHz lockstep node uses no executor. :class:`FastLoop` keeps one rclpy wait set holding
the node's hot subscriptions and a guard condition that the process's stop state
(:data:`delta_common.stop.STOP`) triggers, blocks in ``rcl_wait`` (GIL released) and takes
messages directly with ``take_message``. In the two-process lockstep ping-pong that halves
the CPU per step against ``SingleThreadedExecutor`` (about 165 against 330-400 µs per
process per step, 1.4-2x the steps/s), it lets a node wait for *the* message it needs
(:meth:`FastLoop.wait_for_stamp`), and it stops cleanly: SIGINT and SIGTERM wake the wait
and :meth:`FastLoop.wait` raises :class:`~delta_common.stop.StopRequested`. ``raw=True``
subscriptions with the codecs of :mod:`delta_common.messages` cut the CPU per step by about
another quarter. ``rclpy.experimental.EventsExecutor`` is as cheap as FastLoop when spun
with a finite timeout, but its ``spin()`` (no timeout) runs no callback and ignores
SIGINT/SIGTERM in rclpy 7.1.6, so it is not used. Everything else the node owns (parameter
services, timers, rclpy's ``/clock`` reader under ``use_sim_time``, ordinary callback
subscriptions) is served by a plain executor, ``spin_once(0)`` (about 150 µs), every
``housekeeping_period_s`` of loop time (None: never, for realtime loops that cannot afford
the hiccup).

Services (the node's parameter services, and those made with :meth:`FastLoop.create_service`,
e.g. ``~/reset``) are watched by the loop's wait set: a request wakes the loop, which
serves it at once (``spin_once(0)`` of the housekeeping executor) whatever the
housekeeping period, so ``ros2 param set`` and the experiment's per-episode calls get their
answer in a millisecond, in realtime loops too, while an idle loop costs nothing.

In a composed process (``delta_compose``, :mod:`delta_common.cooperative`) the same loop
parks in the process's one wait set instead of blocking the thread; the node code is the
same.

Several loops may live in one process (one per node object): the stop state wakes all::

    loop = FastLoop(node)
    states = loop.create_subscription(JointState, qos.JOINT_STATES, qos.data_qos(), raw=True)
    while True:
        loop.wait(1.0)                 # raises StopRequested on SIGINT/SIGTERM
        raw = loop.take(states)
        if raw is not None:
            ...
"""

from __future__ import annotations

import contextlib
import gc
import time
from collections.abc import Callable, Iterable, Sequence
from contextlib import ExitStack
from typing import Any

from rclpy.callback_groups import CallbackGroup
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

from delta_common import cooperative
from delta_common.messages import header_stamp_ns
from delta_common.stop import STOP, StopRequested

__all__ = ["DEFAULT_HOUSEKEEPING_PERIOD_S", "DirectTakeGroup", "FastLoop", "StopRequested",
           "freeze_heap"]

DEFAULT_HOUSEKEEPING_PERIOD_S = 0.25


class DirectTakeGroup(CallbackGroup):
    """Callback group of subscriptions that :class:`FastLoop` takes directly.

    Executors never run (or take from) its entities, so the housekeeping executor of the
    same node cannot steal their messages.
    """

    def can_execute(self, entity: Any) -> bool:
        return False

    def beginning_execution(self, entity: Any) -> bool:
        return False

    def ending_execution(self, entity: Any) -> None:
        return None


def _no_callback(_msg: Any) -> None:
    """Subscriptions of a FastLoop never call back."""


class FastLoop:
    """A node's hot loop on one reusable rclpy wait set, without an executor.

    ``wait(timeout_s)`` blocks until one of the loop's subscriptions has data (True), the
    timeout passes (False), or a stop signal arrives (:class:`StopRequested`). ``take``
    returns one message or None. Every ``housekeeping_period_s`` (None: never) ``wait``
    also lets a SingleThreadedExecutor serve the node's other entities once; a request to
    one of the node's services wakes the wait and is served at once.
    """

    def __init__(
        self,
        node: Any,
        subscriptions: Iterable[Any] = (),
        *,
        housekeeping_period_s: float | None = DEFAULT_HOUSEKEEPING_PERIOD_S,
    ) -> None:
        self.node = node
        self.context = node.context
        self._stack = ExitStack()
        self._subs: list[Any] = []
        self._sub_handles: list[Any] = []
        self._takers: dict[int, tuple[Callable[..., Any], Any, bool]] = {}
        self._group = DirectTakeGroup()
        self._guard = GuardCondition(None, None, context=self.context)
        STOP.add_waker(self._guard.trigger, self.context)
        self._wait_set: Any = None
        self._ready: list[bool] = []
        self._housekeeping_period_s = housekeeping_period_s
        self._next_housekeeping = (time.monotonic() + housekeeping_period_s
                                   if housekeeping_period_s is not None else float("inf"))
        # The executor serves the node's other entities: periodically (housekeeping), and
        # at once when a watched service has a request.
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(node)
        self._service_handles: list[Any] = []
        for service in list(getattr(node, "services", ())):
            self._watch_service(service)
        #: The composed process's scheduler (None in a process of its own).
        self._scheduler = cooperative.current()
        self._closed = False
        self._rebuild_wait_set()
        for sub in subscriptions:
            self.add_subscription(sub)

    # -- entities ---------------------------------------------------------------------------
    def create_subscription(
        self, msg_type: Any, topic: str, qos_profile: Any, *, raw: bool = False
    ) -> Any:
        """A subscription taken by this loop (never by an executor)."""
        sub = self.node.create_subscription(
            msg_type, topic, _no_callback, qos_profile, callback_group=self._group, raw=raw
        )
        self.add_subscription(sub)
        return sub

    def add_subscription(self, sub: Any) -> None:
        """Take ``sub`` in this loop (moved to the direct-take group: no more callbacks)."""
        if self._closed:
            raise RuntimeError("FastLoop is closed")
        if sub.callback_group is not self._group:
            sub.callback_group = self._group
            self._group.add_entity(sub)
        handle = sub.handle
        self._stack.enter_context(handle)  # keep it alive while the loop uses it
        self._subs.append(sub)
        self._sub_handles.append(handle)
        self._takers[id(sub)] = (handle.take_message, sub.msg_type, bool(sub.raw))
        self._rebuild_wait_set()

    def remove_subscription(self, sub: Any) -> None:
        """Stop taking ``sub`` (it keeps its direct-take group: no callbacks either).

        The caller may then destroy it with ``node.destroy_subscription``.
        """
        index = self._subs.index(sub)  # ValueError if it is not in this loop
        del self._subs[index]
        del self._sub_handles[index]
        del self._takers[id(sub)]
        self._rebuild_wait_set()
        # The handle context entered in add_subscription is released at close(); rclpy
        # destroys the subscription once no one uses it.

    def create_service(self, srv_type: Any, name: str, callback: Callable[..., Any]) -> Any:
        """A service of the node, served as soon as a request comes (see the class doc)."""
        service = self.node.create_service(srv_type, name, callback)
        self._watch_service(service)
        return service

    def _watch_service(self, service: Any) -> None:
        handle = service.handle
        self._stack.enter_context(handle)
        self._service_handles.append(handle)
        if getattr(self, "_position", None) is not None:
            self._rebuild_wait_set()

    def _rebuild_wait_set(self) -> None:
        self._position = {id(sub): i for i, sub in enumerate(self._subs)}
        #: Subscription subsets of :meth:`wait` (by the subscriptions' ids) -> indices, handles.
        self._subsets: dict[tuple[int, ...] | None, tuple[tuple[int, ...], list[Any]]] = {}
        self._wait_set = _rclpy.WaitSet(len(self._subs), 1, 0, 0, len(self._service_handles),
                                        0, self.context.handle)
        self._ready = [False] * len(self._subs)

    @property
    def subscriptions(self) -> list[Any]:
        """The subscriptions this loop takes."""
        return list(self._subs)

    # -- waiting and taking -----------------------------------------------------------------
    def _check_stop(self) -> None:
        if STOP.signal is not None or not self.context.ok():
            raise StopRequested()

    def wait(self, timeout_s: float, subscriptions: Sequence[Any] | None = None) -> bool:
        """Block until a subscription has data (True) or ``timeout_s`` passes (False).

        ``subscriptions``: wake only for these (a subset of the loop's); data arriving on
        the others waits in DDS, without waking this thread, for the next take. A request
        to a watched service is served here, and the wait returns (False unless a
        subscription has data too).
        """
        if STOP.signal is not None:
            raise StopRequested()
        if time.monotonic() >= self._next_housekeeping:
            self.housekeeping()
        key = None if subscriptions is None else tuple(map(id, subscriptions))
        subset = self._subsets.get(key)
        if subset is None:
            subset = self._subset(subscriptions)
        indices, handles = subset
        scheduler = self._scheduler
        if scheduler is not None and scheduler.in_task():
            flags, served = scheduler.block(handles, self._service_handles, timeout_s)
            if STOP.signal is not None or scheduler.stopping:
                raise StopRequested()
        else:
            ws = self._wait_set
            ws.clear_entities()
            for handle in handles:
                ws.add_subscription(handle)
            for handle in self._service_handles:
                ws.add_service(handle)
            ws.add_guard_condition(self._guard.handle)
            ws.wait(int(timeout_s * 1e9))
            flags = [ws.is_ready("subscription", slot) for slot in range(len(indices))]
            served = any(ws.is_ready("service", slot)
                         for slot in range(len(self._service_handles)))
            self._check_stop()
        if served:
            self.serve()
        ready_flags = self._ready
        for i in range(len(ready_flags)):
            ready_flags[i] = False
        for slot, i in enumerate(indices):
            ready_flags[i] = flags[slot]
        return True in flags

    def _subset(self, subscriptions: Sequence[Any] | None) -> tuple[tuple[int, ...],
                                                                    list[Any]]:
        """``(indices, handles)`` of ``subscriptions`` (None: all), kept for the next wait."""
        if subscriptions is None:
            indices = tuple(range(len(self._sub_handles)))
            key = None
        else:
            position = self._position
            indices = tuple(position[id(sub)] for sub in subscriptions)
            key = tuple(map(id, subscriptions))
        subset = (indices, [self._sub_handles[i] for i in indices])
        if len(self._subsets) < 64:
            self._subsets[key] = subset
        return subset

    def ready(self, sub: Any) -> bool:
        """Whether ``sub`` had data at the last :meth:`wait` (it may still be empty)."""
        return self._ready[self._subs.index(sub)]

    def take(self, sub: Any) -> Any:
        """One message of ``sub`` (bytes for a raw subscription), or None."""
        take, msg_type, raw = self._takers[id(sub)]
        got = take(msg_type, raw)
        return None if got is None else got[0]

    def take_with_info(self, sub: Any) -> tuple[Any, dict[str, Any]] | None:
        """``(message, info)``; info has ``source_timestamp``/``received_timestamp`` (ns)."""
        take, msg_type, raw = self._takers[id(sub)]
        return take(msg_type, raw)

    def wait_for_message(self, sub: Any, timeout_s: float) -> Any:
        """The next message of ``sub``; :class:`TimeoutError` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self.take(sub)
            if msg is not None:
                return msg
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(
                    f"no message on {sub.topic_name} within {timeout_s:.3f} s"
                )
            self.wait(min(remaining, 0.1))

    def wait_for_stamp(
        self,
        sub: Any,
        stamp_ns_value: int,
        timeout_s: float,
        *,
        stamp_of: Callable[[Any], int] = header_stamp_ns,
        on_other: Callable[[Any, int], None] | None = None,
    ) -> Any:
        """The message of ``sub`` stamped ``stamp_ns_value`` (lockstep: the answer to step k).

        Messages with other stamps are handed to ``on_other(msg, stamp)`` (count them as
        rejected there) and skipped. ``stamp_of`` reads the stamp (for a raw subscription:
        :func:`delta_common.cdr.stamp_ns`). :class:`TimeoutError` after ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        take, msg_type, raw = self._takers[id(sub)]
        while True:
            got = take(msg_type, raw)
            if got is not None:
                msg = got[0]
                stamp = stamp_of(msg)
                if stamp == stamp_ns_value:
                    return msg
                if on_other is not None:
                    on_other(msg, stamp)
                continue
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(
                    f"no message stamped {stamp_ns_value} ns on {sub.topic_name}"
                    f" within {timeout_s:.3f} s"
                )
            self.wait(min(remaining, 0.1))

    def housekeeping(self) -> None:
        """Serve the node's other entities (services, timers, ``/clock``) once, now."""
        if self._housekeeping_period_s is not None:
            self._next_housekeeping = time.monotonic() + self._housekeeping_period_s
        self.serve()

    def serve(self) -> None:
        """One ``spin_once(0)`` of the node's executor (a ready service, timer, ...)."""
        with contextlib.suppress(ExternalShutdownException):
            self._executor.spin_once(timeout_sec=0.0)

    def close(self) -> None:
        """Release the handles and the executor (also done when the node is destroyed)."""
        if self._closed:
            return
        self._closed = True
        STOP.remove_waker(self._guard.trigger)
        self._stack.close()
        with contextlib.suppress(Exception):
            self._executor.shutdown(timeout_sec=0.1)
        with contextlib.suppress(Exception):
            self._guard.destroy()

    def __enter__(self) -> FastLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def freeze_heap() -> None:
    """Before a hot loop: collect, then move every object alive to the garbage collector's
    permanent generation (``gc.freeze``). The loop allocates little, but a full collection
    would otherwise walk every module, message type and PyBullet object of the process
    (milliseconds, in the middle of a 1 ms cycle); frozen objects are never scanned."""
    gc.collect()
    gc.freeze()
