"""The stop state of a process: SIGINT and SIGTERM ask every node in it to stop. No rclpy import.

One :data:`STOP` per process, whatever runs in it: one node, several node objects sharing
one process (composition), or a tool such as ``delta_replay``. :meth:`StopState.install`
comes first, before rclpy is even imported (:func:`delta_common.node_main.run_node` and the
console scripts call it), so a stop signal at any moment of the start-up ends the process
cleanly: it is remembered, and the node stops at its first look at the state.

What a signal does: the handler only sets the state (no exception raised inside arbitrary
code, no ROS call from the signal thread). A waker thread, woken through
``signal.set_wakeup_fd``, calls every registered waker (each
:class:`~delta_common.fast_loop.FastLoop` registers its guard condition, so a loop blocked
in ``rcl_wait`` returns at once and stops in its own thread). If the process is still
running :data:`STUCK_STOP_S` later, the waker shuts the registered ROS contexts down under
it: the node's thread is then blocked in C
code (a DDS write that waits on a dead reader's shared-memory port was seen), and the
blocked call returns with an error. A second SIGINT/SIGTERM while stopping kills the
process at once (default action). SIGUSR1 prints every thread's Python stack on stderr
(``faulthandler``; :class:`~delta_common.processes.ProcessSet` sends it to a node that did
not stop on SIGINT).

rclpy's own signal handlers are never installed (``init_ros`` passes
``SignalHandlerOptions.NO``): they shut the context down from the signal thread while the
node's thread may be inside ``publish`` or ``take``, a race that now and then crashed a
node with SIGSEGV on Ctrl-C.
"""

from __future__ import annotations

import contextlib
import faulthandler
import os
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

#: Seconds a stop may take before the waker shuts the ROS contexts down under the node.
STUCK_STOP_S = 2.0
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopRequested(Exception):  # noqa: N818 - a request, not an error
    """SIGINT/SIGTERM arrived (or the ROS context was shut down): leave the loop."""


class StopState:
    """Whether (and by which signal) this process was asked to stop, and who to wake."""

    def __init__(self) -> None:
        self.signal: int | None = None
        self._lock = threading.Lock()
        #: ``waker -> ROS context``: called on a stop signal; the contexts are shut down
        #: if the stop gets stuck.
        self._wakers: dict[Callable[[], Any], Any] = {}
        self._waker_thread: threading.Thread | None = None
        self._wakeup_fd = -1
        self._deadline: threading.Timer | None = None

    @property
    def requested(self) -> bool:
        """True once a stop signal has arrived (or :meth:`request` was called)."""
        return self.signal is not None

    def check(self) -> None:
        """Raise :class:`StopRequested` if a stop was requested."""
        if self.signal is not None:
            raise StopRequested()

    def request(self, signum: int = signal.SIGINT) -> None:
        """Stop as if ``signum`` had arrived (a node ending itself, tests)."""
        if self.signal is None:
            self.signal = signum

    def reset(self) -> None:
        """Forget a stop (tests that run several sessions in one process)."""
        self.signal = None

    # -- signals --------------------------------------------------------------------------------
    def install(self) -> None:
        """Catch SIGINT/SIGTERM (and SIGUSR1 for stacks) from now on; idempotent.

        The waker thread needs the main thread (``signal.set_wakeup_fd``); called from
        another thread, only the flag is set by signals (Python runs handlers in the main
        thread anyway).
        """
        if threading.current_thread() is not threading.main_thread():
            return
        for signum in STOP_SIGNALS:
            signal.signal(signum, self._on_signal)
        # A process started with them blocked (delta_common.processes, so that a signal
        # during the interpreter's own start-up waits for this handler): take them now.
        signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
        with contextlib.suppress(AttributeError, ValueError, OSError):  # stderr has no fd
            faulthandler.register(signal.SIGUSR1, all_threads=True)
        if self._waker_thread is None:
            read_fd, self._wakeup_fd = os.pipe()
            os.set_blocking(self._wakeup_fd, False)
            self._waker_thread = threading.Thread(target=self._wake_on_signals, args=(read_fd,),
                                                  name="stop_signal_waker", daemon=True)
            self._waker_thread.start()
        signal.set_wakeup_fd(self._wakeup_fd, warn_on_full_buffer=False)

    @contextlib.contextmanager
    def caught(self, *, restore: bool) -> Iterator[None]:
        """:meth:`install` for the block; ``restore``: give the previous handlers back at
        its end (a console script's ``main`` called from Python, as tests do)."""
        previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
        self.install()
        try:
            yield
        finally:
            if restore and threading.current_thread() is threading.main_thread():
                for signum, handler in previous.items():
                    signal.signal(signum, handler)
                signal.set_wakeup_fd(-1)

    def _on_signal(self, signum: int, _frame: Any) -> None:
        if self.signal is not None:
            # Second signal while stopping: take the default action (terminate) now.
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        self.signal = signum

    # -- wakers ---------------------------------------------------------------------------------
    def add_waker(self, wake: Callable[[], Any], context: Any = None) -> None:
        """Call ``wake()`` on a stop signal (a loop's guard condition ``trigger``); shut
        ``context`` down if the stop is stuck."""
        with self._lock:
            self._wakers[wake] = context

    def remove_waker(self, wake: Callable[[], Any]) -> None:
        """Forget a waker (its loop is closed)."""
        with self._lock:
            self._wakers.pop(wake, None)

    def _wake_on_signals(self, read_fd: int) -> None:
        """The waker thread: each byte the C signal handler writes wakes every waker."""
        while True:
            try:
                data = os.read(read_fd, 64)
            except OSError:
                return
            if not data:
                return
            with self._lock:
                wakers = list(self._wakers)
            for wake in wakers:
                with contextlib.suppress(Exception):  # a loop closing meanwhile
                    wake()
            if self._deadline is None:
                self._deadline = threading.Timer(STUCK_STOP_S, self._shut_down_stuck_contexts)
                self._deadline.daemon = True
                self._deadline.start()

    def _shut_down_stuck_contexts(self) -> None:
        with self._lock:
            contexts = {id(c): c for c in self._wakers.values() if c is not None}
        for context in contexts.values():
            with contextlib.suppress(Exception):
                context.try_shutdown()


#: The stop state of this process.
STOP = StopState()
