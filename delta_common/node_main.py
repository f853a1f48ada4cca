"""How every node runs: its entry point, start-up, and a clean stop. rclpy is imported late.

A node is a class (or function) that takes a :class:`RosSession` and makes its ROS node(s)
in it; :func:`run_node` runs it::

    class ControllerNode:
        def __init__(self, session: RosSession) -> None:
            self.node = session.create_node("delta_controller")
            ...
        def run(self) -> int:          # the loop; StopRequested ends it
            ...

    def main(argv=None) -> int:
        return run_node("delta_controller", ControllerNode, argv)

Start-up and stop: :func:`run_node` installs the process's stop state
(:data:`delta_common.stop.STOP`) first, then imports rclpy, checks the params files (a bad
file gives a one-line reason), calls ``rclpy.init`` without rclpy's own signal handlers,
makes the node object and runs it. A :class:`~delta_common.ros_params.ParameterValidationError`
or bad ROS arguments become one line ``<name>: <reason>`` on stderr and exit code 2, a stop
signal exit code 0, anything else a traceback and 1.

The console scripts (``delta_simulator``, ...) and :func:`delta_experiment.graph.node_argv`
(``python -m delta_common.node_main delta_sim.node ...``) enter through :func:`launch`, which
installs the stop state before the node's module (and with it rclpy) is imported: a SIGINT
or SIGTERM at any moment of the start-up ends the node cleanly (exit 0, no traceback), for
every node alike, the recorder included.

Several node objects in one process: a :class:`RosSession` holds one ROS context and any
number of nodes; every :class:`~delta_common.fast_loop.FastLoop` registers with the one stop
state, so one signal stops them all, and :meth:`RosSession.close` ends them together.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import re
import sys
import tempfile
import traceback
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from typing import Any, Protocol

from delta_common.ros_params import ParameterValidationError, check_params_files
from delta_common.stop import STOP, StopRequested

#: Exit codes of :func:`run_node`.
EXIT_OK = 0
EXIT_ERROR = 1
EXIT_BAD_CONFIGURATION = 2

#: Console script -> module of every node of the package (each has ``main(argv)``).
NODE_MODULES: dict[str, str] = {
    "delta_simulator": "delta_sim.node",
    "delta_trajectory": "delta_traj.node",
    "delta_controller": "delta_control.node",
    "delta_recorder": "delta_bag.recorder_node",
    "delta_can_bridge": "delta_can.bridge_node",
    "delta_visualizer": "delta_viz.node",
}


class RosStartupError(RuntimeError):
    """rclpy could not start (bad ROS arguments); the message is one line."""


class NodeObject(Protocol):
    """What a node class makes: ``run()`` is its loop, returning the exit code."""

    def run(self) -> int | None: ...


# -- start-up -------------------------------------------------------------------------------
def _one_line_rcl_error(exc: Exception) -> str:
    text = " ".join(str(exc).split())
    text = text.replace("failed to initialize rcl: ", "")
    # rcl appends ", at /path/file.c:123" source locations: drop them.
    return re.sub(r",? at /\S+:\d+", "", text).strip().rstrip(",")


def init_ros(args: Sequence[str] | None = None, *, context: Any = None) -> Any:
    """``rclpy.init`` with the stop state and one-line errors; returns the context.

    The process gets the project's Fast DDS profile unless ``FASTRTPS_DEFAULT_PROFILES_FILE``
    says otherwise (:func:`~delta_common.config.use_default_fastdds_profile`).

    Raises :class:`ParameterValidationError` (bad params file) or :class:`RosStartupError`
    (other bad ROS arguments), each with a one-line message. rcl's own error log lines are
    swallowed on failure and passed through on success.
    """
    args = list(sys.argv if args is None else args)
    check_params_files(args)
    STOP.install()
    from delta_common.config import use_default_fastdds_profile

    use_default_fastdds_profile()  # read by Fast DDS at the first participant
    import rclpy
    from rclpy.signals import SignalHandlerOptions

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
    """What :func:`run_node` hands the node: its context, arguments, node factory."""

    def __init__(self, context: Any, args: Sequence[str]) -> None:
        self.context = context
        self.args = list(args)
        self.nodes: list[Any] = []
        self._stack = ExitStack()

    @property
    def user_args(self) -> list[str]:
        """The command-line arguments that are not ROS arguments."""
        import rclpy

        return rclpy.utilities.remove_ros_args(self.args)

    def create_node(self, name: str, **kwargs: Any) -> Any:
        """``rclpy.create_node`` in this context; destroyed when the session ends."""
        import rclpy

        node = rclpy.create_node(name, context=self.context, **kwargs)
        self.nodes.append(node)
        return node

    def on_close(self, callback: Callable[[], Any]) -> None:
        """Run ``callback`` when the session ends (before the nodes are destroyed)."""
        self._stack.callback(callback)

    def close(self) -> None:
        """Run the close callbacks, destroy the nodes, shut the context down."""
        import rclpy

        try:
            self._stack.close()
        finally:
            for node in reversed(self.nodes):
                with contextlib.suppress(Exception):
                    node.destroy_node()
            self.nodes.clear()
            rclpy.try_shutdown(context=self.context)


def setup_node(session: RosSession, name: str, specs: Sequence[Any]) -> tuple[Any, Any, Any]:
    """``(node, logger, parameters)``: the node ``name`` made in ``session``, its parameter
    table ``specs`` declared and validated (:func:`~delta_common.ros_params.declare_parameters`),
    and its process moved to SCHED_FIFO if the table has ``realtime_priority``."""
    from delta_common.realtime import apply_realtime_priority
    from delta_common.ros_params import declare_parameters

    node = session.create_node(name)
    params = declare_parameters(node, specs)
    if "realtime_priority" in params:
        apply_realtime_priority(node, params.realtime_priority)
    return node, node.get_logger(), params


def run_node(
    name: str,
    body: Callable[[RosSession], NodeObject | int | None],
    argv: Sequence[str] | None = None,
) -> int:
    """Run a node with clean start-up and stop; the process exit code.

    ``body(session)`` makes the node object (its ``run()`` is then called) or is itself the
    whole node (its return value is the exit code). 0: done (or a stop signal ended it);
    2: bad parameters or ROS arguments (one line ``<name>: <reason>`` on stderr); 1: any
    other exception (traceback).
    """
    STOP.install()
    from rclpy.executors import ExternalShutdownException

    args = list(sys.argv if argv is None else argv)
    session: RosSession | None = None
    try:
        context = init_ros(args)
        session = RosSession(context, args)
        made = body(session)
        code = made.run() if hasattr(made, "run") else made
        return EXIT_OK if code is None else int(code)
    except (ParameterValidationError, RosStartupError) as exc:
        print(f"{name}: {exc}", file=sys.stderr, flush=True)
        return EXIT_BAD_CONFIGURATION
    except (StopRequested, KeyboardInterrupt, ExternalShutdownException):
        return EXIT_OK
    except Exception:  # report and exit non-zero
        if STOP.requested:
            # A publish raced the context shutdown that the stop signal triggered.
            return EXIT_OK
        traceback.print_exc()
        return EXIT_ERROR
    finally:
        import rclpy

        if session is not None:
            try:
                session.close()
            except Exception:  # stopping anyway
                traceback.print_exc()
        else:
            rclpy.try_shutdown()


# -- entry points ---------------------------------------------------------------------------
def launch(node: str, argv: Sequence[str] | None = None) -> int:
    """Run the node of ``node`` (a console-script name of :data:`NODE_MODULES` or a module
    with ``main(argv)``), the stop state installed before its module is imported."""
    STOP.install()
    module = importlib.import_module(NODE_MODULES.get(node, node))
    return int(module.main(argv))


def _console_script(name: str) -> Callable[[], int]:
    def main() -> int:
        return launch(name)

    main.__name__ = name
    main.__doc__ = f"Console script ``{name}`` (:mod:`{NODE_MODULES[name]}`)."
    return main


delta_simulator = _console_script("delta_simulator")
delta_trajectory = _console_script("delta_trajectory")
delta_controller = _console_script("delta_controller")
delta_recorder = _console_script("delta_recorder")
delta_can_bridge = _console_script("delta_can_bridge")
delta_visualizer = _console_script("delta_visualizer")


if __name__ == "__main__":  # python -m delta_common.node_main NODE [--ros-args ...]
    if len(sys.argv) < 2:
        print("usage: python -m delta_common.node_main NODE [args]; NODE: "
              + ", ".join(NODE_MODULES), file=sys.stderr)
        sys.exit(EXIT_BAD_CONFIGURATION)
    sys.exit(launch(sys.argv[1], [sys.argv[0], *sys.argv[2:]]))
