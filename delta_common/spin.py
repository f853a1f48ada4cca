"""How every node runs: start-up, its 1 kHz loop, and a clean stop on Ctrl-C or SIGTERM. Uses rclpy.

The choice (measured by scripts/bench_transport.py, docs/executor.md): the hot loop of a
1 kHz lockstep node uses no executor. :class:`FastLoop` keeps one rclpy wait set holding
the node's hot subscriptions and a signal guard condition, blocks in ``rcl_wait`` (GIL
released) and takes messages directly with ``take_message``. In the two-process lockstep
ping-pong that halves the CPU per step against ``SingleThreadedExecutor`` (about 165
against 330-400 µs per process per step, 1.4-2x the steps/s), it lets a
node wait for *the* message it needs (:meth:`FastLoop.wait_for_stamp`), and it stops
cleanly: SIGINT and SIGTERM wake the wait and :meth:`FastLoop.wait` raises
:class:`StopRequested`. ``raw=True`` subscriptions with the codecs of :mod:`delta_common.messages`
cut the CPU per step by about another quarter. ``rclpy.experimental.EventsExecutor`` is as cheap as
FastLoop when spun with a finite timeout, but its ``spin()`` (no timeout) runs no callback
and ignores SIGINT/SIGTERM in rclpy 7.1.6, so it is not used. Everything else the node
owns (parameter services, timers, rclpy's ``/clock`` reader under ``use_sim_time``,
ordinary callback subscriptions) is served by a plain executor, ``spin_once(0)`` (about
150 µs), every ``housekeeping_period_s`` of loop time (None: never, for realtime loops
that cannot afford the hiccup). Nodes that are not on the hot path may simply call
:func:`spin_callbacks`.

Start-up and stop (:func:`run_node`): stop-signal handlers are installed *before*
``rclpy.init``, and rclpy's own are not (they shut the context down from the signal
thread, under the feet of a loop that publishes: a rare SIGSEGV on Ctrl-C); a waker
thread triggers every FastLoop's guard condition instead. Params files are checked first
so a bad file gives a one-line reason, a
:class:`~delta_common.ros_params.ParameterValidationError` becomes that one line on
stderr and exit code 2, a stop signal gives exit code 0, anything else a traceback and 1.
A second SIGINT/SIGTERM while stopping kills the process at once (default action).

A node's console script::

    def main(argv=None) -> int:
        return run_node("delta_controller", _run, argv)

    def _run(session: RosSession) -> None:
        node = session.create_node("delta_controller")
        params = declare_parameters(node, CONTROLLER_PARAMS)
        loop = FastLoop(node)
        states = loop.create_subscription(JointState, qos.JOINT_STATES, qos.data_qos())
        while True:
            loop.wait(1.0)                 # raises StopRequested on SIGINT/SIGTERM
            msg = loop.take(states)
            if msg is not None:
                ...
"""

from __future__ import annotations

import contextlib
import faulthandler
import gc
import os
import re
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
from contextlib import ExitStack
from typing import Any

import rclpy
from rclpy.callback_groups import CallbackGroup
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerOptions

from delta_common.messages import header_stamp_ns
from delta_common.realtime import MAX_PRIORITY, RealtimeError, current_policy, set_fifo_priority
from delta_common.ros_params import ParameterValidationError, ParamSpec, check_params_files

#: Exit codes of :func:`run_node`.
EXIT_OK = 0
EXIT_ERROR = 1
EXIT_BAD_CONFIGURATION = 2

DEFAULT_HOUSEKEEPING_PERIOD_S = 0.25


class StopRequested(Exception):  # noqa: N818 - a request, not an error
    """SIGINT/SIGTERM arrived (or the ROS context was shut down): leave the loop."""


class RosStartupError(RuntimeError):
    """rclpy could not start (bad ROS arguments); the message is one line."""


class DiscoveryTimeoutError(TimeoutError):
    """Publishers/subscriptions did not match their peers in time."""


# -- stop signals -----------------------------------------------------------------------------
_stop_state: dict[str, int | None] = {"signal": None}
_installed = {"done": False}
#: ``(guard condition, context)`` of the live FastLoops: the waker thread triggers the guards
#: on a stop signal (and shuts the contexts down if the stop gets stuck).
_stop_guards: set[tuple[Any, Any]] = set()
_stop_guards_lock = threading.Lock()
_waker: dict[str, Any] = {"thread": None, "deadline": None}
#: Seconds a stop may take before the waker shuts the ROS contexts down under the node.
STUCK_STOP_S = 2.0


def _wake_loops_on_signals(read_fd: int) -> None:
    """The waker thread: each byte the C signal handler writes (``signal.set_wakeup_fd``)
    triggers every FastLoop's guard condition, so that a loop blocked in ``rcl_wait``
    returns at once and stops in its own thread. Nothing here shuts the context down."""
    while True:
        try:
            data = os.read(read_fd, 64)
        except OSError:
            return
        if not data:
            return
        with _stop_guards_lock:
            guards = list(_stop_guards)
        for guard, _context in guards:
            with contextlib.suppress(Exception):  # a loop closing meanwhile
                guard.trigger()
        if _waker["deadline"] is None:
            _waker["deadline"] = threading.Timer(STUCK_STOP_S, _shut_down_stuck_contexts)
            _waker["deadline"].daemon = True
            _waker["deadline"].start()


def _shut_down_stuck_contexts() -> None:
    """Still running ``STUCK_STOP_S`` after a stop signal: the node's thread is blocked in
    C code (a DDS write that waits on a dead reader's shared-memory port was seen). Shut
    the contexts down, as rclpy's own handler would have at once: the blocked call then
    returns with an error and the node ends."""
    with _stop_guards_lock:
        contexts = {id(c): c for _g, c in _stop_guards}
    for context in contexts.values():
        with contextlib.suppress(Exception):
            context.try_shutdown()


def _start_waker() -> None:
    if _waker["thread"] is not None or threading.current_thread() is not threading.main_thread():
        return
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    thread = threading.Thread(target=_wake_loops_on_signals, args=(read_fd,),
                              name="stop_signal_waker", daemon=True)
    thread.start()
    _waker["thread"] = thread


def _on_stop_signal(signum: int, _frame: Any) -> None:
    if _stop_state["signal"] is not None:
        # Second signal while stopping: take the default action (terminate) now.
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
        return
    _stop_state["signal"] = signum


def install_stop_signals() -> None:
    """SIGINT and SIGTERM set the stop flag instead of raising inside arbitrary code, and
    wake every :class:`FastLoop` (a waker thread triggers their guard conditions).

    rclpy's own signal handlers are not installed (``init_ros`` passes
    ``SignalHandlerOptions.NO``): they shut the context down from the signal thread while
    the node's thread may be inside ``publish`` or ``take``, a race that now and then
    crashed a node with SIGSEGV on Ctrl-C. Here the node's own thread sees the flag,
    leaves its loop and shuts down in order.
    """
    signal.signal(signal.SIGINT, _on_stop_signal)
    signal.signal(signal.SIGTERM, _on_stop_signal)
    _start_waker()
    # SIGUSR1: every thread's Python stack on stderr (the node's log), also from inside C
    # code; ProcessSet sends it to a node that did not stop on SIGINT.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    _installed["done"] = True


def stop_requested() -> bool:
    """True once SIGINT/SIGTERM has arrived."""
    return _stop_state["signal"] is not None


def stop_signal() -> int | None:
    """The first stop signal received, or None."""
    return _stop_state["signal"]


def request_stop(signum: int = signal.SIGINT) -> None:
    """Set the stop flag as if ``signum`` had arrived (tests, or a node ending itself)."""
    if _stop_state["signal"] is None:
        _stop_state["signal"] = signum


def reset_stop() -> None:
    """Clear the stop flag (tests that run several sessions in one process)."""
    _stop_state["signal"] = None


# -- start-up -------------------------------------------------------------------------------
def _one_line_rcl_error(exc: Exception) -> str:
    text = " ".join(str(exc).split())
    text = text.replace("failed to initialize rcl: ", "")
    # rcl appends ", at /path/file.c:123" source locations: drop them.
    return re.sub(r",? at /\S+:\d+", "", text).strip().rstrip(",")


def init_ros(args: Sequence[str] | None = None, *, context: Any = None) -> Any:
    """``rclpy.init`` with stop signals and one-line errors; returns the context.

    Raises :class:`ParameterValidationError` (bad params file) or :class:`RosStartupError`
    (other bad ROS arguments), each with a one-line message. rcl's own error log lines are
    swallowed on failure and passed through on success.
    """
    args = list(sys.argv if args is None else args)
    check_params_files(args)
    install_stop_signals()
    context = context if context is not None else rclpy.get_default_context()
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        failure: Exception | None = None
        try:
            rclpy.init(args=args, context=context,
                       signal_handler_options=SignalHandlerOptions.NO)
        except Exception as exc:  # RCLError, UnknownROSArgsError, ...
            failure = exc
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        if failure is None:
            captured.seek(0)
            text = captured.read()
            if text:
                sys.stderr.buffer.write(text)
                sys.stderr.flush()
    if failure is not None:
        name = type(failure).__name__
        if name == "UnknownROSArgsError":
            raise RosStartupError(f"unknown ROS arguments: {failure}") from None
        message = _one_line_rcl_error(failure)
        if "param" in message.lower():
            raise ParameterValidationError(message) from None
        raise RosStartupError(message or name) from None
    return context


class RosSession:
    """What :func:`run_node` hands the node body: its context, arguments, node factory."""

    def __init__(self, context: Any, args: Sequence[str]) -> None:
        self.context = context
        self.args = list(args)
        self.nodes: list[Any] = []
        self._stack = ExitStack()

    @property
    def user_args(self) -> list[str]:
        """The command-line arguments that are not ROS arguments."""
        return rclpy.utilities.remove_ros_args(self.args)

    def create_node(self, name: str, **kwargs: Any) -> Any:
        """``rclpy.create_node`` in this context; destroyed when the session ends."""
        node = rclpy.create_node(name, context=self.context, **kwargs)
        self.nodes.append(node)
        return node

    def on_close(self, callback: Callable[[], Any]) -> None:
        """Run ``callback`` when the session ends (before the nodes are destroyed)."""
        self._stack.callback(callback)

    def close(self) -> None:
        """Run the close callbacks, destroy the nodes, shut the context down."""
        try:
            self._stack.close()
        finally:
            for node in reversed(self.nodes):
                with contextlib.suppress(Exception):
                    node.destroy_node()
            self.nodes.clear()
            rclpy.try_shutdown(context=self.context)


def run_node(
    name: str,
    body: Callable[[RosSession], int | None],
    argv: Sequence[str] | None = None,
) -> int:
    """Run a node body with clean start-up and stop; the process exit code.

    0: the body returned (or a stop signal ended it); 2: bad parameters or ROS arguments
    (one line ``<name>: <reason>`` on stderr); 1: any other exception (traceback).
    """
    args = list(sys.argv if argv is None else argv)
    session: RosSession | None = None
    try:
        context = init_ros(args)
        session = RosSession(context, args)
        code = body(session)
        return EXIT_OK if code is None else int(code)
    except (ParameterValidationError, RosStartupError) as exc:
        print(f"{name}: {exc}", file=sys.stderr, flush=True)
        return EXIT_BAD_CONFIGURATION
    except (StopRequested, KeyboardInterrupt, ExternalShutdownException):
        return EXIT_OK
    except Exception:  # report and exit non-zero
        if stop_requested():
            # A publish raced the context shutdown that the stop signal triggered.
            return EXIT_OK
        traceback.print_exc()
        return EXIT_ERROR
    finally:
        if session is not None:
            try:
                session.close()
            except Exception:  # stopping anyway
                traceback.print_exc()
        else:
            rclpy.try_shutdown()


# -- the hot loop ----------------------------------------------------------------------------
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
    also lets a SingleThreadedExecutor serve the node's other entities once.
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
        with _stop_guards_lock:
            _stop_guards.add((self._guard, self.context))
        self._wait_set: Any = None
        self._ready: list[bool] = []
        self._housekeeping_period_s = housekeeping_period_s
        self._next_housekeeping = time.monotonic() + (housekeeping_period_s or 0.0)
        self._executor: SingleThreadedExecutor | None = None
        if housekeeping_period_s is not None:
            self._executor = SingleThreadedExecutor(context=self.context)
            self._executor.add_node(node)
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

    def _rebuild_wait_set(self) -> None:
        self._position = {id(sub): i for i, sub in enumerate(self._subs)}
        if self._subs:
            self._wait_set = _rclpy.WaitSet(
                len(self._subs), 1, 0, 0, 0, 0, self.context.handle
            )
        else:
            self._wait_set = _rclpy.WaitSet(0, 1, 0, 0, 0, 0, self.context.handle)
        self._ready = [False] * len(self._subs)

    @property
    def subscriptions(self) -> list[Any]:
        """The subscriptions this loop takes."""
        return list(self._subs)

    # -- waiting and taking -----------------------------------------------------------------
    def _check_stop(self) -> None:
        if _stop_state["signal"] is not None or not self.context.ok():
            raise StopRequested()

    def wait(self, timeout_s: float, subscriptions: Sequence[Any] | None = None) -> bool:
        """Block until a subscription has data (True) or ``timeout_s`` passes (False).

        ``subscriptions``: wake only for these (a subset of the loop's); data arriving on
        the others waits in DDS, without waking this thread, for the next take.
        """
        self._check_stop()
        if self._executor is not None and time.monotonic() >= self._next_housekeeping:
            self.housekeeping()
        ws = self._wait_set
        ws.clear_entities()
        if subscriptions is None:
            indices = range(len(self._sub_handles))
        else:
            position = self._position
            indices = [position[id(sub)] for sub in subscriptions]
        for i in indices:
            ws.add_subscription(self._sub_handles[i])
        ws.add_guard_condition(self._guard.handle)
        ws.wait(int(timeout_s * 1e9))
        self._check_stop()
        any_ready = False
        ready_flags = self._ready
        for i in range(len(ready_flags)):
            ready_flags[i] = False
        for slot, i in enumerate(indices):
            ready = ws.is_ready("subscription", slot)
            ready_flags[i] = ready
            any_ready = any_ready or ready
        return any_ready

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
        if self._executor is None:
            return
        if self._housekeeping_period_s is not None:
            self._next_housekeeping = time.monotonic() + self._housekeeping_period_s
        with contextlib.suppress(ExternalShutdownException):
            self._executor.spin_once(timeout_sec=0.0)

    def close(self) -> None:
        """Release the handles and the executor (also done when the node is destroyed)."""
        if self._closed:
            return
        self._closed = True
        with _stop_guards_lock:
            _stop_guards.discard((self._guard, self.context))
        self._stack.close()
        if self._executor is not None:
            with contextlib.suppress(Exception):
                self._executor.shutdown(timeout_sec=0.1)
        with contextlib.suppress(Exception):
            self._guard.destroy()

    def __enter__(self) -> FastLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wait_for_matched(
    publishers: Sequence[Any] = (),
    subscriptions: Sequence[Any] = (),
    *,
    timeout_s: float = 20.0,
    settle_s: float = 0.2,
    poll_s: float = 0.02,
) -> None:
    """Wait until every publisher has a subscriber and every subscription a publisher.

    Lockstep must not publish step 0 before the peer's reader exists (volatile QoS would
    drop it). ``settle_s`` more seconds let the peer match its own endpoints too.
    Raises :class:`DiscoveryTimeoutError` (naming the topics still unmatched) or
    :class:`StopRequested`.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if stop_requested():
            raise StopRequested()
        missing = [p.topic_name for p in publishers if p.get_subscription_count() < 1]
        missing += [s.topic_name for s in subscriptions if s.get_publisher_count() < 1]
        if not missing:
            break
        if time.monotonic() > deadline:
            raise DiscoveryTimeoutError(
                f"no peers within {timeout_s:.1f} s on: {', '.join(missing)}"
            )
        time.sleep(poll_s)
    if settle_s > 0:
        time.sleep(settle_s)


def wait_for_subscribers(required: Sequence[tuple[Any, int]], *, timeout_s: float = 60.0,
                         poll_s: float = 0.01) -> None:
    """Wait until each ``(publisher, n)`` has at least ``n`` matched readers.

    Used before the first message of a topic that a recorder must not miss (volatile QoS
    gives a late reader nothing of what came before). Raises :class:`DiscoveryTimeoutError`
    naming the topics short of readers, or :class:`StopRequested`.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if stop_requested():
            raise StopRequested()
        short = [f"{p.topic_name} ({p.get_subscription_count()}/{n})" for p, n in required
                 if p is not None and p.get_subscription_count() < n]
        if not short:
            return
        if time.monotonic() > deadline:
            raise DiscoveryTimeoutError(
                f"too few readers within {timeout_s:.1f} s on: {', '.join(short)}")
        time.sleep(poll_s)


def freeze_heap() -> None:
    """Before a hot loop: collect, then move every object alive to the garbage collector's
    permanent generation (``gc.freeze``). The loop allocates little, but a full collection
    would otherwise walk every module, message type and PyBullet object of the process
    (milliseconds, in the middle of a 1 ms cycle); frozen objects are never scanned."""
    gc.collect()
    gc.freeze()


#: The ``realtime_priority`` parameter of every node with a 1 kHz loop (docs/executor.md).
REALTIME_PRIORITY_PARAM = ParamSpec(
    "realtime_priority", 0, "SCHED_FIFO priority of every thread of the node's process "
    "(0 = normal scheduling); needs root, CAP_SYS_NICE or 'ulimit -r', else a warning and "
    "normal scheduling", range=(0, MAX_PRIORITY), read_only=True)


def apply_realtime_priority(node: Any, priority: int) -> bool:
    """Move the node's process to SCHED_FIFO ``priority`` (0: leave it); True if it is.

    Refused by the kernel: a warning, and the node goes on under normal scheduling (as
    ``ros2_control``'s ``controller_manager`` does with its ``thread_priority``).
    """
    if priority <= 0:
        return False
    log = node.get_logger()
    try:
        result = set_fifo_priority(int(priority))
    except RealtimeError as exc:
        log.warning(f"{exc.strerror or exc}; running with normal scheduling")
        return False
    log.info(f"real-time scheduling: {current_policy()} on {result.threads} threads")
    return True


def spin_callbacks(node: Any, *, period_s: float = 0.5) -> None:
    """Run ``node``'s callbacks until a stop signal (returns then; callback style nodes).

    SingleThreadedExecutor with a finite timeout: measured to work and stop cleanly (the
    EventsExecutor's ``spin()`` does neither in rclpy 7.1.6, see docs/executor.md).
    """
    executor = SingleThreadedExecutor(context=node.context)
    executor.add_node(node)
    try:
        while not stop_requested() and node.context.ok():
            executor.spin_once(timeout_sec=period_s)
    except ExternalShutdownException:
        pass
    finally:
        executor.shutdown(timeout_sec=0.1)
