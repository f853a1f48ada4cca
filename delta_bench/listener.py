"""A node in the measuring process that takes the graph's samples in a thread of its own:
the one base of the benchmark suite's listener (:class:`delta_bench.suite.SampleListener`)
and the realtime tests' (``test/realtime_helpers.py``). It lives here, outside the runtime
packages, as benchmark helpers and test fixtures must; rclpy is imported only when a
listener is made.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator, Sequence
from typing import Any


@contextlib.contextmanager
def thread_priority(priority: int) -> Iterator[bool]:
    """The calling thread under SCHED_FIFO ``priority`` for the block (threads it creates
    meanwhile inherit it); yields whether it is. ``priority`` 0, or not permitted here
    (no root or CAP_SYS_NICE): nothing changes."""
    moved = False
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            moved = True
        except (PermissionError, OSError):
            pass
    try:
        yield moved
    finally:
        if moved:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


class LoopListener:
    """A node of its own rclpy context whose :class:`~delta_common.fast_loop.FastLoop`
    takes samples in a daemon thread until :meth:`stop`.

    The context, the node and the subscriptions (:meth:`_subscribe`) are made under
    SCHED_FIFO ``priority`` where permitted (``fifo`` says whether): the DDS threads created
    then inherit it, so that the receive thread of a measuring process is not the one a
    loaded machine starves. The thread runs at ``run_priority`` (0: normal scheduling; only
    where ``fifo``) and calls :meth:`_take` after each wake-up of the loop. The exception
    that ended the thread early is kept in ``error`` for the owner to report.
    """

    def __init__(self, domain_id: int, node_name: str, *, priority: int = 0,
                 run_priority: int = 0, args: Sequence[str] | None = None) -> None:
        import rclpy

        from delta_common.fast_loop import FastLoop

        self._rclpy = rclpy
        with thread_priority(priority) as self.fifo:
            self.context = rclpy.Context()
            rclpy.init(args=None if args is None else list(args), context=self.context,
                       domain_id=domain_id)
            self.node = rclpy.create_node(node_name, context=self.context)
            self.loop = FastLoop(self.node, housekeeping_period_s=None)
            self._subscribe(self.loop)
        self.run_priority = run_priority if self.fifo else 0
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name=node_name, daemon=True)
        self.thread.start()

    def _subscribe(self, loop: Any) -> None:
        """Create the subscriptions on ``loop`` (before the thread starts)."""
        raise NotImplementedError

    def _take(self, loop: Any) -> None:
        """Take what waits on the subscriptions (in the listener's thread)."""
        raise NotImplementedError

    def _run(self) -> None:
        try:
            with thread_priority(self.run_priority):
                while not self._stop.is_set():
                    if self.loop.wait(0.1):
                        self._take(self.loop)
        except BaseException as exc:  # reported by the owner (after stop)
            if not self._stop.is_set():
                self.error = exc

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> bool:
        """End the thread, the loop, the node and the context; False if already done."""
        if self._stop.is_set():
            return False
        self._stop.set()
        self.thread.join(timeout=5)
        self.loop.close()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)
        return True
