"""Several node loops on one thread: the cooperative scheduler of ``delta_compose``. Uses rclpy.

A composed process (:mod:`delta_common.compose`) holds several node objects, each with its
own loop written as for a process of its own: ``FastLoop.wait`` blocks until one of the
node's subscriptions has data. Here every such loop runs in a greenlet of the process's one
thread, and a *hub* replaces the blocking: a loop that waits parks itself (what it waits
for, until when) and switches to the hub; the hub waits once, in one rclpy wait set holding
every parked loop's subscriptions and watched services, then switches to each loop whose
wait is over, in rank order (the critical path first: plant or bridge, then controller,
trajectory, visualiser, recorder). Nothing else changes in the nodes: their topics,
parameters, services and ``/diagnostics`` are those of separate processes, and Fast DDS
delivers between them in-process (the writer hands the sample to the reader directly).

Why greenlets and not a thread per node (measured, docs/executor.md): under the GIL,
threads that hand a step to each other pay a thread wake-up and a GIL hand-over per
message, and a thread runnable elsewhere holds the GIL the woken one needs. The lockstep
trio (simulator, controller, trajectory) ran at 0.75-0.8x real time as three threads under
SCHED_FIFO and at 2.4-3.3x as three greenlets, in the same loaded hour. A greenlet switch
is a few hundred nanoseconds and no system call; the one wait set serves all loops.

Rules for node code that runs here (they hold for every node of this package):

* block only in :meth:`FastLoop.wait <delta_common.fast_loop.FastLoop.wait>` or
  :func:`pause` (not ``time.sleep``): a call that blocks the thread stops every loop of the
  process (:mod:`delta_common.discovery` and the polling recorder and visualiser use
  :func:`pause`);
* threads of a node's own (the recorder's bag writer, the CAN bridge's SYNC and receive
  threads) stay threads: they run beside the hub and take the GIL as before.

Outside a composed process (:func:`current` is None) :func:`pause` is ``time.sleep`` and
``FastLoop.wait`` blocks in its own wait set, as always.
"""

from __future__ import annotations

import contextlib
import enum
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from delta_common.stop import STOP, StopRequested

__all__ = ["CooperativeScheduler", "Task", "current", "pause"]

_SCHEDULER: dict[str, CooperativeScheduler | None] = {"current": None}
#: Seconds between two looks at the parked loops' services while the hub never blocks.
SERVICE_CHECK_S = 0.01


def current() -> CooperativeScheduler | None:
    """The scheduler installed in this process (``delta_compose``), or None."""
    return _SCHEDULER["current"]


def pause(seconds: float) -> None:
    """Sleep ``seconds``: inside a composed loop, park it and let the others run."""
    scheduler = _SCHEDULER["current"]
    if scheduler is not None and scheduler.in_task():
        scheduler.block((), (), seconds)
    else:
        time.sleep(seconds)


class TaskState(enum.Enum):
    RUNNABLE = "runnable"
    WAITING = "waiting"
    DONE = "done"


@dataclass(eq=False)
class Task:
    """One node loop in the scheduler: its greenlet, what it waits for, how it ended."""

    name: str
    rank: int
    greenlet: Any
    state: TaskState = TaskState.RUNNABLE
    subscriptions: Sequence[Any] = ()
    services: Sequence[Any] = ()
    deadline: float = 0.0
    #: What :meth:`CooperativeScheduler.block` returns to it: (ready per subscription,
    #: any watched service ready).
    result: tuple[list[bool], bool] = field(default_factory=lambda: ([], False))
    #: The body's return value (its exit code) once done.
    code: int | None = None
    #: The traceback of an exception that ended the body (not StopRequested).
    error: str | None = None

    @property
    def done(self) -> bool:
        return self.state is TaskState.DONE


class CooperativeScheduler:
    """Runs node loops (greenlets) on the calling thread over one rclpy wait set.

    ``spawn(name, body, rank)`` adds a loop; :meth:`run` runs them until every one has
    ended. A loop parks in :meth:`block` (called by ``FastLoop.wait`` and :func:`pause`).
    A stop signal wakes every parked loop (the process's stop state triggers the hub's
    guard condition); their ``FastLoop.wait`` then raises ``StopRequested``.
    """

    def __init__(self, context: Any) -> None:
        import greenlet
        from rclpy.guard_condition import GuardCondition
        from rclpy.impl.implementation_singleton import rclpy_implementation

        self.context = context
        self._greenlet = greenlet
        self._rclpy = rclpy_implementation
        self._hub = greenlet.getcurrent()
        self._tasks: list[Task] = []
        self._current: Task | None = None
        self._guard = GuardCondition(None, None, context=context)
        STOP.add_waker(self._guard.trigger, context)
        self._wait_set: Any = None
        self._capacity = (-1, -1)
        #: Set once the hub saw a stop (signal, or the ROS context shut down): every
        #: parked loop's wait then raises StopRequested.
        self.stopping = False
        #: Hub iterations and waits that returned at once (for the benchmark's profile).
        self.iterations = 0

    # -- installation -----------------------------------------------------------------------
    def install(self) -> CooperativeScheduler:
        """Make this the process's scheduler: FastLoops created from now on park here."""
        if _SCHEDULER["current"] is not None and _SCHEDULER["current"] is not self:
            raise RuntimeError("a cooperative scheduler is already installed")
        _SCHEDULER["current"] = self
        return self

    def uninstall(self) -> None:
        """Forget this scheduler (the process's loops block on their own again)."""
        if _SCHEDULER["current"] is self:
            _SCHEDULER["current"] = None
        STOP.remove_waker(self._guard.trigger)
        with contextlib.suppress(Exception):  # context already shut down
            self._guard.destroy()

    # -- tasks ------------------------------------------------------------------------------
    def spawn(self, name: str, body: Callable[[], int | None], rank: int = 0) -> Task:
        """Add a loop; ``body()`` runs in its own greenlet at the next :meth:`run` pass.

        Loops of lower ``rank`` run first when several are ready. ``StopRequested`` ends a
        body with code 0; any other exception ends it with its traceback in
        :attr:`Task.error` (the others go on; the caller decides).
        """
        task = Task(name, rank, None)

        def main(*_: Any) -> None:
            try:
                code = body()
                task.code = 0 if code is None else int(code)
            except StopRequested:
                task.code = 0
            except BaseException:  # reported by the container
                task.error = traceback.format_exc()
                task.code = 1
            finally:
                task.state = TaskState.DONE

        task.greenlet = self._greenlet.greenlet(main, parent=self._hub)
        self._tasks.append(task)
        self._tasks.sort(key=lambda t: t.rank)
        return task

    @property
    def tasks(self) -> list[Task]:
        return list(self._tasks)

    def in_task(self) -> bool:
        """Whether the caller runs inside one of this scheduler's loops."""
        return self._current is not None and self._greenlet.getcurrent() is not self._hub

    def block(self, subscriptions: Sequence[Any], services: Sequence[Any],
              timeout_s: float) -> tuple[list[bool], bool]:
        """Park the calling loop until one of ``subscriptions`` (rcl handles) has data, one
        of ``services`` has a request, ``timeout_s`` passes or a stop signal arrives.

        Returns the readiness of each subscription and whether a service is ready.
        """
        task = self._current
        if task is None or self._greenlet.getcurrent() is self._hub:
            raise RuntimeError("CooperativeScheduler.block called outside a composed loop")
        task.subscriptions = subscriptions
        task.services = services
        task.deadline = time.monotonic() + max(0.0, timeout_s)
        task.state = TaskState.WAITING
        return self._hub.switch()

    # -- the hub ----------------------------------------------------------------------------
    def _wait_set_for(self, n_subs: int, n_services: int) -> Any:
        if self._capacity[0] < n_subs or self._capacity[1] < n_services:
            self._capacity = (max(n_subs, self._capacity[0]), max(n_services,
                                                                   self._capacity[1]))
            self._wait_set = self._rclpy.WaitSet(self._capacity[0], 1, 0, 0,
                                                 self._capacity[1], 0, self.context.handle)
        return self._wait_set

    def run(self, after_first_pass: Callable[[], None] | None = None) -> None:
        """Run the loops until each has ended (a stop signal ends them all).

        ``after_first_pass`` is called once every loop has run up to its first wait (the
        nodes are made: e.g. to check what they declared).

        One hub iteration: run every loop whose wait is over (rank order), then look at the
        parked ones' subscriptions without blocking; only if none is ready (or
        :data:`SERVICE_CHECK_S` after the last time) wait, blocking, for their
        subscriptions and services at once. A lockstep graph is never idle (each step
        readies the next loop at once), and the ~30 service handles of four nodes would
        otherwise cost every iteration (measured: the largest item of the hub's own time).
        """
        tasks = self._tasks
        first = True
        next_service_check = 0.0
        while True:
            for task in tasks:  # rank order
                if task.state is TaskState.RUNNABLE:
                    self._current = task
                    try:
                        task.greenlet.switch(task.result)
                    finally:
                        self._current = None
            if first:
                first = False
                if after_first_pass is not None:
                    after_first_pass()
            waiting = [t for t in tasks if t.state is TaskState.WAITING]
            if not waiting:
                if all(t.done for t in tasks):
                    return
                continue
            self.iterations += 1
            now = time.monotonic()
            # First a look without blocking and without the services (the common case of
            # a lockstep graph: the loop that just parked has readied another one).
            stop = STOP.requested  # asked without a signal (STOP.request): no guard trigger
            ready = False
            if not stop and now < next_service_check:
                ready = self._poll(waiting, 0.0, False, now)
            if not ready:
                next_service_check = now + SERVICE_CHECK_S
                timeout = 0.0 if stop else max(0.0, min(t.deadline for t in waiting) - now)
                self._poll(waiting, timeout, True, now, stop)

    def _poll(self, waiting: list[Task], timeout: float, with_services: bool, now: float,
              stop: bool = False) -> bool:
        """One rcl wait over the parked loops (their services too if ``with_services``);
        mark the loops whose wait is over runnable; whether any is."""
        n_subs = sum(len(t.subscriptions) for t in waiting)
        n_services = sum(len(t.services) for t in waiting) if with_services else 0
        ws = self._wait_set_for(n_subs, n_services)
        ws.clear_entities()
        for t in waiting:
            for handle in t.subscriptions:
                ws.add_subscription(handle)
            if with_services:
                for handle in t.services:
                    ws.add_service(handle)
        ws.add_guard_condition(self._guard.handle)
        ws.wait(int(timeout * 1e9))
        if timeout > 0.0:
            now = time.monotonic()
        is_ready = ws.is_ready
        if is_ready("guard_condition", 0) or (with_services and not self.context.ok()):
            stop = True
        if stop:
            self.stopping = True
        sub_slot = service_slot = 0
        any_runnable = False
        for t in waiting:
            count = len(t.subscriptions)
            flags = [is_ready("subscription", sub_slot + i) for i in range(count)]
            sub_slot += count
            served = False
            if with_services:
                count = len(t.services)
                served = any(is_ready("service", service_slot + i) for i in range(count))
                service_slot += count
            if stop or served or now >= t.deadline or True in flags:
                t.result = (flags, served)
                t.state = TaskState.RUNNABLE
                any_runnable = True
        return any_runnable
