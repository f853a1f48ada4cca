"""``delta_compose NODE...``: several of the graph's nodes in one process (composition). Uses rclpy.

    delta_compose simulator controller trajectory recorder --ros-args --params-file graph.yaml
    delta_compose can_bridge controller --ros-args -p delta_controller:law:=tdcios

NODE is one of :data:`COMPOSABLE` (``simulator``, ``can_bridge``, ``controller``,
``trajectory``, ``recorder``, ``visualizer``). Each stays its own rclpy node with its own
name, parameters, services, ``/diagnostics`` and topics, on one ROS context (one DDS
participant), so outside subscribers, recorders and bags see the same graph as with one
process per node; between the nodes of the process Fast DDS delivers in-process. Their
loops run on one thread, in :class:`delta_common.cooperative.CooperativeScheduler`
(greenlets over one wait set; why not threads: that module and docs/executor.md): the
critical path plant (or bridge) -> controller -> plant wakes no other process and no other
thread.

Parameters, the ROS way: a params file with one section per node name
(``delta_simulator: ros__parameters: {...}``; ``/**`` for every node); ``-p
node_name:param:=value`` for one node; a bare ``-p param:=value`` goes to every composed node
that has the parameter, and is an error when none has it (a name that one of them has in
another sense is the caller's to prefix). Bad values stop the process with one line naming
the node and the parameter (exit status 2), as each node alone does.

The process runs until SIGINT/SIGTERM (one signal stops every node) or until every node
has ended (a simulator with ``steps`` ends; the others go on, as their processes would).
Exit status: 0, 2 for bad parameters, else the first non-zero status of a node (a node
that fails with an exception stops the others: status 1 and its traceback).
SCHED_FIFO: the process runs at the highest ``realtime_priority`` of its nodes.
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import yaml

from delta_common.node_main import (
    EXIT_BAD_CONFIGURATION,
    EXIT_OK,
    RosSession,
    RosStartupError,
    init_ros,
)
from delta_common.ros_params import (
    DECLARED_NAMES,
    SHARED_OVERRIDES,
    ParameterValidationError,
    params_files_in,
)
from delta_common.stop import STOP

PROG = "delta_compose"


@dataclass(frozen=True)
class Composable:
    """A node kind ``delta_compose`` can load: its ROS node name, where its body is
    (``body(session)`` as for :func:`delta_common.node_main.run_node`), and its rank in
    the scheduler (the critical path first)."""

    node_name: str
    module: str
    body: str
    rank: int

    def load(self) -> Callable[[RosSession], Any]:
        return getattr(importlib.import_module(self.module), self.body)


#: The node kinds, by the name given on the command line.
COMPOSABLE: dict[str, Composable] = {
    "simulator": Composable("delta_simulator", "delta_sim.node", "SimulatorNode", 0),
    "can_bridge": Composable("delta_can_bridge", "delta_can.bridge_node", "_run", 0),
    "controller": Composable("delta_controller", "delta_control.node", "ControllerNode", 1),
    "trajectory": Composable("delta_trajectory", "delta_traj.node", "TrajectoryNode", 2),
    "recorder": Composable("delta_recorder", "delta_bag.recorder_ros", "record", 3),
    "visualizer": Composable("delta_visualizer", "delta_viz.node", "VisualizerNode", 4),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("nodes", nargs="+", metavar="NODE", choices=list(COMPOSABLE),
                        help="nodes to run in this process: " + ", ".join(COMPOSABLE))
    return parser


def _ros_sections(args: Sequence[str]) -> list[list[str]]:
    """The arguments of each ``--ros-args`` section."""
    sections: list[list[str]] = []
    current: list[str] | None = None
    for arg in args:
        if arg == "--ros-args":
            current = []
            sections.append(current)
        elif arg == "--":
            current = None
        elif current is not None:
            current.append(arg)
    return sections


def shared_override_names(args: Sequence[str]) -> set[str]:
    """Parameter names that go to every node of the process: bare ``-p name:=value`` and the
    keys of wildcard (``/**``) sections of the params files."""
    names: set[str] = set()
    for section in _ros_sections(args):
        for flag, value in itertools.pairwise(section):
            if flag in ("-p", "--param") and ":=" in value:
                target = value.split(":=", 1)[0]
                if ":" not in target:
                    names.add(target)
    for path in params_files_in(args):
        with open(path, encoding="utf-8") as stream:
            data = yaml.safe_load(stream) or {}
        for key, section in data.items():
            if "*" in str(key) and isinstance(section, dict):
                names.update((section.get("ros__parameters") or {}).keys())
    return names


def _user_args(args: Sequence[str]) -> list[str]:
    out: list[str] = []
    in_ros = False
    for arg in args:
        if arg == "--ros-args":
            in_ros = True
        elif arg == "--":
            in_ros = False
        elif not in_ros:
            out.append(arg)
    return out


def run(kinds: Sequence[str], args: Sequence[str]) -> int:
    """Run the nodes ``kinds`` in this process with ROS arguments ``args``; the exit status."""
    from rclpy.executors import ExternalShutdownException

    from delta_common.cooperative import CooperativeScheduler

    session: RosSession | None = None
    scheduler: CooperativeScheduler | None = None
    try:
        SHARED_OVERRIDES.update(shared_override_names(args))
        context = init_ros(args)
        session = RosSession(context, args)
        scheduler = CooperativeScheduler(context).install()
        failures: dict[str, str] = {}

        def task_body(kind: str) -> Callable[[], int | None]:
            body = COMPOSABLE[kind].load()

            def main() -> int | None:
                try:
                    made = body(session)
                    return made.run() if hasattr(made, "run") else made
                except (ParameterValidationError, RosStartupError) as exc:
                    failures[kind] = f"{COMPOSABLE[kind].node_name}: {exc}"
                    STOP.request()
                    return EXIT_BAD_CONFIGURATION
                except ExternalShutdownException:
                    return EXIT_OK
                except Exception:
                    if STOP.requested:
                        return EXIT_OK  # a publish raced the shutdown of a stop
                    STOP.request()  # one node failed: stop them all, as a crash would
                    raise
            return main

        tasks = [scheduler.spawn(kind, task_body(kind), COMPOSABLE[kind].rank)
                 for kind in kinds]
        scheduler.run(after_first_pass=lambda: _check_shared(failures))
        for reason in failures.values():
            print(f"{PROG}: {reason}", file=sys.stderr, flush=True)
        if failures:
            return EXIT_BAD_CONFIGURATION
        code = EXIT_OK
        for task in tasks:
            if task.error:
                print(f"{PROG}: {task.name} failed:\n{task.error}", file=sys.stderr,
                      flush=True)
            if task.code and code == EXIT_OK:
                code = task.code
        return code
    except (ParameterValidationError, RosStartupError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr, flush=True)
        return EXIT_BAD_CONFIGURATION
    except KeyboardInterrupt:
        return EXIT_OK
    finally:
        import rclpy

        if scheduler is not None:
            scheduler.uninstall()
        if session is not None:
            session.close()
        else:
            rclpy.try_shutdown()
        SHARED_OVERRIDES.clear()


def _check_shared(failures: dict[str, str]) -> None:
    """After every node declared its parameters: each shared override must be some node's."""
    unused = sorted(SHARED_OVERRIDES - DECLARED_NAMES - {"use_sim_time"})
    if unused and not failures:
        failures["parameters"] = (f"parameter '{unused[0]}' is not a parameter of any node of "
                                  "this process")
        STOP.request()


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``delta_compose``."""
    STOP.install()
    args = list(sys.argv if argv is None else argv)
    options = build_parser().parse_args(_user_args(args)[1:])
    duplicates = sorted({k for k in options.nodes if options.nodes.count(k) > 1})
    if duplicates:
        print(f"{PROG}: node '{duplicates[0]}' given twice (one node of each name per graph)",
              file=sys.stderr)
        return EXIT_BAD_CONFIGURATION
    return run(options.nodes, args)


if __name__ == "__main__":
    sys.exit(main())
