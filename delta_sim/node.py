"""``delta_simulator``: the PyBullet Delta plant behind the graph's topics (a thin shell).

Publishes ``/joint_states`` (measured, quantised positions; encoder-difference velocities;
effort = drive torque of the previous step, before the gear's losses, as a drive's 0x6077
"torque actual" reports it: the command itself unless the drive clipped it),
``/platform_pose`` (true plate position, task frame) and, in lockstep, ``/clock``. Takes
``/effort_command``: a command is rejected by its stamp before it is decoded, rejections
are counted on ``/diagnostics`` and logged at most once a second.

Timing modes (ARCHITECTURE.md):

* ``lockstep`` (default): the simulator owns time. At step k it publishes ``/clock`` and
  the state stamped t_k, waits for the ``/effort_command`` stamped t_k, applies it and steps
  the physics by h. Commands with other stamps or bad content are rejected and counted. No
  answer within ``lockstep_timeout`` ends the node with a clear error (exit code 3; so do
  peers that do not appear within ``startup_timeout``).
* ``realtime``: the plant steps on the wall clock at 1 kHz. Each step applies the newest
  valid command; once the newest command is older than ``watchdog_timeout`` the plant
  applies zero torque and counts a watchdog trip (once per outage).

Episodes (a graph that stays up across runs): the first starts once the peers are there;
after ``steps`` the node exits (``after_steps:=exit``, the default) or stays up
(``after_steps:=wait_for_reset``). ``~/reset`` (``std_srvs/srv/Trigger``) starts the next
episode, at once or after the running one is cut short: a new plant at the start pose
(bit-identical to a fresh process), plant time and stamps from 0 again, the ``steps`` and
``seed`` parameters as they are then. ``/diagnostics`` carries ``episode`` (1, 2, ...) and
``episode state`` (``running``, ``done``, ``reset``), published at once when an episode ends.

Sample stamps are plant time ``k * h`` in both modes (delta_common.timebase). A plant fault
(joint range, speed, loop closure, non-finite state) puts the plant in its safe state: zero
torque from then on, an ERROR on ``/diagnostics`` and in the log.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from geometry_msgs.msg import PointStamped
from rclpy.duration import Duration
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from delta_common import qos
from delta_common.cdr import peek_stamp_ns
from delta_common.config import load_scenarios
from delta_common.diagnostics import (
    LEVEL_ERROR,
    REJECTED,
    WATCHDOG_TRIPS,
    LoopDiagnostics,
    RejectionLog,
)
from delta_common.discovery import (
    RECORDERS_PARAM,
    startup_timeout_param,
    wait_for_matched,
    wait_for_subscribers,
)
from delta_common.fast_loop import FastLoop, freeze_heap
from delta_common.messages import (
    clock_layout,
    effort_command_codec,
    joint_states_codec,
    pose_layout,
)
from delta_common.node_main import RosSession, run_node, setup_node
from delta_common.realtime import REALTIME_PRIORITY_PARAM
from delta_common.robot_config import load_robot_config
from delta_common.ros_params import (
    ParamSpec,
    load_config,
)
from delta_common.stop import StopRequested
from delta_common.timebase import step_stamp_ns
from delta_traj.trajectory import path_start_joints

NODE_NAME = "delta_simulator"
EXIT_LOCKSTEP_TIMEOUT = 3
MISSED_CYCLES = "missed cycles"
PLANT_FAULTS = "plant faults"
PROGRESS_EVERY_STEPS = 1000

SIMULATOR_PARAMS = (
    REALTIME_PRIORITY_PARAM,
    ParamSpec("mode", "lockstep", "timing mode", choices=("lockstep", "realtime"),
              read_only=True),
    ParamSpec("steps", 0, "1 ms steps of an episode (0: until stopped); read at each "
              "episode's start", range=(0, 1_000_000_000)),
    ParamSpec("after_steps", "exit", "after an episode's steps: exit, or stay up until "
              "~/reset starts the next", choices=("exit", "wait_for_reset"), read_only=True),
    ParamSpec("robot_config", "", "robot YAML (empty: config/robot.yaml)", read_only=True),
    ParamSpec("scenarios_config", "", "scenarios YAML giving the start pose (empty: default)",
              read_only=True),
    ParamSpec("seed", 0, "seed of the encoder noise; read at each episode's start",
              range=(0, 2**31 - 1)),
    ParamSpec("lockstep_timeout", 10.0, "lockstep: seconds to wait for the command of a step",
              range=(0.01, 3600.0), unit="s"),
    ParamSpec("watchdog_timeout", 0.005, "realtime: command age beyond which zero torque "
              "is applied", range=(0.001, 1.0), unit="s"),
    ParamSpec("expected_subscribers", 1, "readers of /joint_states to wait for before step 0",
              range=(0, 100), read_only=True),
    startup_timeout_param("the peers at start", 60.0),
    ParamSpec("startup_settle", 1.0, "seconds to wait after discovery, for peers to match "
              "each other", range=(0.0, 60.0), unit="s", read_only=True),
    RECORDERS_PARAM,
    ParamSpec("publish_clock", True, "lockstep: publish /clock at every step", read_only=True),
    qos.QOS_DEPTH_PARAM,
)


#: The one decoder of ``/effort_command`` in this process (decoding is read-only).
_EFFORT_COMMAND = effort_command_codec()


def _stamp_or_unknown(raw: bytes) -> int:
    """The stamp of a command read in place, -1 when the bytes do not say (O(1))."""
    stamp = peek_stamp_ns(raw)
    return -1 if stamp is None else stamp


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """File descriptor 2 to /dev/null for the block (C libraries that print on import)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


#: Reasons of a rejection by stamp alone (constants: no text is built per message).
NOT_AWAITED = "stamp does not answer the step awaited"
IN_THE_FUTURE = "stamp is in the future of the plant"
NOT_NEWER = "stamp is not newer than the command held"
#: Messages taken per wake-up of the realtime loop before it looks at the clock again: a
#: flood on /effort_command delays the step by at most one such batch (issue 13).
MAX_TAKES_PER_WAKE = 32


class CommandGate:
    """Validation and watchdog of effort commands (ROS-free logic of both modes).

    :meth:`offer` reads the stamp first (O(1), :func:`~delta_common.cdr.peek_stamp_ns`)
    and decodes only a command that could be applied, so a flood of commands with wrong
    stamps costs a few microseconds each. In realtime it keeps the newest valid command.
    """

    def __init__(self, watchdog_ns: int) -> None:
        self.watchdog_ns = watchdog_ns
        self.torque = np.zeros(3)
        self.stamp_ns: int | None = None
        self.tripped = False
        self.last_reason = ""
        self.last_stamp_ns: int | None = None  # stamp of the last message offered

    def offer(self, raw: bytes, *, expected_ns: int | None = None,
              newest_allowed_ns: int | None = None) -> str | None:
        """Accept a serialized command as the one to apply, or return why it is rejected
        (a constant string for a rejection by stamp; :attr:`last_stamp_ns` has the stamp)."""
        stamp = peek_stamp_ns(raw)
        self.last_stamp_ns = stamp
        reason = None if stamp is None else self._stamp_problem(stamp, expected_ns,
                                                                newest_allowed_ns)
        if reason is None:
            stamp, values, reason = _EFFORT_COMMAND.decode(raw)
            self.last_stamp_ns = stamp
            if reason is None:
                reason = self._stamp_problem(stamp, expected_ns, newest_allowed_ns)
        if reason is not None:
            self.last_reason = reason
            return reason
        self.torque[:] = values
        self.stamp_ns = stamp
        return None

    def _stamp_problem(self, stamp: int, expected_ns: int | None,
                       newest_allowed_ns: int | None) -> str | None:
        if expected_ns is not None:
            return None if stamp == expected_ns else NOT_AWAITED
        if newest_allowed_ns is not None and stamp > newest_allowed_ns:
            return IN_THE_FUTURE
        if self.stamp_ns is not None and stamp <= self.stamp_ns:
            return NOT_NEWER
        return None

    def torque_at(self, now_ns: int) -> tuple[np.ndarray, bool]:
        """Realtime: the torque to apply at plant time ``now_ns``, and whether it tripped now."""
        fresh = self.stamp_ns is not None and now_ns - self.stamp_ns <= self.watchdog_ns
        if fresh:
            self.tripped = False
            return self.torque, False
        newly = not self.tripped and self.stamp_ns is not None
        self.tripped = True
        return np.zeros(3), newly


class SimulatorNode:
    """The node: parameters, publishers, the plant, and one loop per timing mode."""

    def __init__(self, session: RosSession) -> None:
        self.node, self.log, self.p = setup_node(session, NODE_NAME, SIMULATOR_PARAMS)
        robot_cfg = load_config(load_robot_config, "robot_config", self.p.robot_config)
        scenarios_cfg = load_config(load_scenarios, "scenarios_config", self.p.scenarios_config)
        self.period_ns = robot_cfg.period_ns
        with _quiet_stderr():  # pybullet prints its build time on stderr when imported
            from delta_sim.plant import DeltaPlant
        self.robot_cfg = robot_cfg
        self.plant_class = DeltaPlant
        self.plant = DeltaPlant(robot_cfg, seed=self.p.seed)
        session.on_close(lambda: self.plant.close())
        self.geometry = self.plant.geometry
        self.q0 = path_start_joints(self.geometry, scenarios_cfg)
        depth = self.p.qos_depth
        self.state_pub = self.node.create_publisher(JointState, qos.JOINT_STATES,
                                                    qos.data_qos(depth))
        self.pose_pub = self.node.create_publisher(PointStamped, qos.PLATFORM_POSE,
                                                   qos.data_qos(depth))
        self.clock_pub = None
        if self.p.mode == "lockstep" and self.p.publish_clock:
            self.clock_pub = self.node.create_publisher(Clock, qos.CLOCK, qos.clock_qos())
        housekeeping = 0.25 if self.p.mode == "lockstep" else None
        self.loop = FastLoop(self.node, housekeeping_period_s=housekeeping)
        session.on_close(self.loop.close)
        self.cmd_sub = self.loop.create_subscription(JointState, qos.EFFORT_COMMAND,
                                                     qos.data_qos(depth), raw=True)
        # Serialized in place (delta_common.cdr): no message conversion at 1 kHz.
        self.state_layout = joint_states_codec().layout
        self.pose_layout = pose_layout()
        self.clock_layout = clock_layout()
        self.gate = CommandGate(round(self.p.watchdog_timeout * 1e9))
        nominal = self.period_ns / 1e9 if self.p.mode == "realtime" else None
        self.diag = LoopDiagnostics(self.node, nominal_period_s=nominal,
                                    counters=(REJECTED, WATCHDOG_TRIPS, MISSED_CYCLES,
                                              PLANT_FAULTS),
                                    warn_counters=(WATCHDOG_TRIPS, REJECTED, MISSED_CYCLES))
        self.diag.set_value("mode", self.p.mode)
        self.rejections = RejectionLog(self.log, self.diag)
        self.fault = ""
        self.prev_q: list[float] | None = None
        self.episode = 0
        self.steps = self.p.steps
        self.reset_requested = False
        self.reset_service = self.loop.create_service(Trigger, "~/reset", self._on_reset)

    # -- publishing -------------------------------------------------------------------------
    def publish_state(self, k: int, state: Any) -> int:
        stamp = step_stamp_ns(k, self.period_ns)
        q = state.q.tolist()
        prev = self.prev_q
        rate = 1e9 / self.period_ns
        qd = [(a - b) * rate for a, b in zip(q, prev, strict=True)] if prev else [0.0] * 3
        self.prev_q = q
        # effort = the drive torque of the step that ended now, before the gear's losses:
        # what a CiA 402 drive reports as 0x6077 (docs/control.md); the TDE's τ_{t-L}.
        self.state_pub.publish(self.state_layout.pack(q + qd + state.tau_drive.tolist(),
                                                      stamp))
        # The state first: it is on the lockstep critical path (each publish costs tens of
        # µs per matched reader in Fast DDS here, docs/benchmarks.md); pose and clock after.
        self.pose_pub.publish(self.pose_layout.pack(state.plate.tolist(), stamp))
        if self.clock_pub is not None:
            self.clock_pub.publish(self.clock_layout.pack((), stamp))
        return stamp

    def apply(self, k: int, torque: np.ndarray) -> Any:
        if self.fault:
            torque = np.zeros(3)
        state = self.plant.step(torque)
        if state.fault and not self.fault:
            self.fault = f"step {k + 1}: {state.fault}"
            self.plant.clear_pending_commands()  # the drive disables now, not d steps later
            self.diag.count(PLANT_FAULTS)
            self.diag.set_status(LEVEL_ERROR, f"safe state (zero torque): {self.fault}")
            self.log.error(f"plant fault, safe state (zero torque) from now on: {self.fault}")
        return state

    def _reject(self, raw: bytes, stamp: int | None, reason: str = NOT_AWAITED) -> None:
        """Count a rejected command; at most one log line a second (RejectionLog)."""
        self.rejections.reject(qos.EFFORT_COMMAND, reason, f"stamp {stamp} ns")

    def progress(self, k: int, started: float) -> None:
        steps = self.steps
        wall = time.monotonic() - started
        rtf = (k * self.period_ns / 1e9) / wall if wall > 0 else float("nan")
        total = f"/{steps}" if steps else ""
        self.log.info(f"progress: step {k}{total}, {rtf:.2f}x real time")

    # -- the loops --------------------------------------------------------------------------
    def wait_for_peers(self) -> None:
        wait_for_matched([self.state_pub], [self.cmd_sub], timeout_s=self.p.startup_timeout,
                         settle_s=0.0)
        deadline = time.monotonic() + self.p.startup_timeout
        while self.state_pub.get_subscription_count() < self.p.expected_subscribers:
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"only {self.state_pub.get_subscription_count()} of "
                    f"{self.p.expected_subscribers} /joint_states readers appeared")
            self.loop.wait(0.05)
        extra = self.p.recorders
        wait_for_subscribers([(self.pose_pub, extra), (self.clock_pub, extra)],
                             timeout_s=self.p.startup_timeout)
        end = time.monotonic() + self.p.startup_settle
        while time.monotonic() < end:
            self.loop.wait(0.05)

    # -- episodes ---------------------------------------------------------------------------
    def _on_reset(self, _request: Trigger.Request, response: Trigger.Response) -> Any:
        self.reset_requested = True
        response.success = True
        response.message = (f"episode {self.episode + 1} starts: steps "
                            f"{self.node.get_parameter('steps').value}, seed "
                            f"{self.node.get_parameter('seed').value}")
        return response

    def begin_episode(self) -> Any:
        """The next episode's plant at the start pose; its initial state."""
        self.episode += 1
        self.reset_requested = False
        self.steps = int(self.node.get_parameter("steps").value)
        seed = int(self.node.get_parameter("seed").value)
        if self.episode > 1:  # a fresh plant, as a new process would have
            self.plant.close()
            self.plant = self.plant_class(self.robot_cfg, seed=seed)
        self.fault = ""
        self.prev_q = None
        self.gate = CommandGate(round(self.p.watchdog_timeout * 1e9))
        while self.loop.take(self.cmd_sub) is not None:
            pass  # answers to the previous episode
        self.diag.clear_status()
        self.diag.set_value("episode", self.episode)
        self.diag.set_value("episode state", "running")
        return self.plant.reset(self.q0)

    def end_episode(self, code: int) -> None:
        state = "reset" if self.reset_requested else ("done" if code == 0 else "failed")
        self.diag.set_value("episode state", state)
        self.diag.publish()

    def wait_for_reset(self) -> None:
        """Idle until ``~/reset``; the report (episode done) again every second meanwhile,
        so a reader that missed the one sent at the episode's end has it soon."""
        self.log.info(f"episode {self.episode} done; waiting for ~/reset")
        while not self.reset_requested:
            # Wakes for service requests (and stop signals) only.
            if not self.loop.wait(1.0, []) and not self.reset_requested:
                self.diag.publish()

    def run_episodes(self, episode: Callable[[Any], int]) -> int:
        """Episode after episode: the first at once, the next ones on ``~/reset``."""
        while True:
            code = episode(self.begin_episode())
            self.end_episode(code)
            if code != 0:
                return code
            if not self.reset_requested:
                if self.p.after_steps == "exit":
                    return 0
                self.wait_for_reset()

    def run_lockstep(self) -> int:
        self.wait_for_peers()
        return self.run_episodes(self.lockstep_episode)

    def lockstep_episode(self, state: Any) -> int:
        self.log.info(f"lockstep: starting ({self.steps or 'unlimited'} steps)")
        steps = self.steps or sys.maxsize
        timeout = self.p.lockstep_timeout
        started = time.monotonic()
        for k in range(steps):
            if self.reset_requested:
                self.log.info(f"lockstep: episode {self.episode} reset at step {k}")
                return 0
            stamp = self.publish_state(k, state)
            while True:
                try:
                    msg = self.loop.wait_for_stamp(self.cmd_sub, stamp, timeout,
                                                   stamp_of=_stamp_or_unknown,
                                                   on_other=self._reject)
                except TimeoutError:
                    self.log.error(f"lockstep: no /effort_command for step {k} (stamp "
                                   f"{stamp} ns) within {timeout:.1f} s: controller dead or "
                                   "not connected; stopping")
                    print(f"{NODE_NAME}: no /effort_command for step {k} within {timeout} s",
                          file=sys.stderr, flush=True)
                    return EXIT_LOCKSTEP_TIMEOUT
                reason = self.gate.offer(msg, expected_ns=stamp)
                if reason is None:
                    break
                self._reject(msg, self.gate.last_stamp_ns, reason)
            state = self.apply(k, self.gate.torque)
            self.diag.tick()
            if (k + 1) % PROGRESS_EVERY_STEPS == 0:
                self.progress(k + 1, started)
        self.publish_state(steps, state)
        self.progress(steps, started)
        self.flush_outputs()
        self.log.info(f"lockstep: done after {steps} steps"
                      + (f" (fault: {self.fault})" if self.fault else ""))
        return 0

    def flush_outputs(self, timeout_s: float = 5.0) -> None:
        """Before exiting: wait until every reliable reader acknowledged what was published
        (a recorder that lags would otherwise lose the last samples with the writer)."""
        timeout = Duration(nanoseconds=int(timeout_s * 1e9))
        for pub in (self.state_pub, self.pose_pub, self.clock_pub):
            if pub is not None and not pub.wait_for_all_acked(timeout):
                self.log.warning(f"{pub.topic_name}: not every reader acknowledged the last "
                                 f"samples within {timeout_s} s")

    def run_realtime(self) -> int:
        self.wait_for_peers()
        return self.run_episodes(self.realtime_episode)

    def realtime_episode(self, state: Any) -> int:
        self.log.info("realtime: starting at 1 kHz on the wall clock")
        steps = self.steps or sys.maxsize
        period = self.period_ns
        next_tick = time.perf_counter_ns()
        started = time.monotonic()
        stamp = self.publish_state(0, state)
        for k in range(steps):
            if self.reset_requested:
                self.log.info(f"realtime: episode {self.episode} reset at step {k}")
                return 0
            next_tick += period
            answered = False
            while True:  # take commands until this step's deadline, a batch at a time
                for _ in range(MAX_TAKES_PER_WAKE):
                    msg = self.loop.take(self.cmd_sub)
                    if msg is None:
                        break
                    reason = self.gate.offer(msg, newest_allowed_ns=stamp)
                    if reason is None:
                        answered = answered or self.gate.stamp_ns == stamp
                    else:
                        self._reject(msg, self.gate.last_stamp_ns, reason)
                remaining = next_tick - time.perf_counter_ns()
                if remaining <= 0:
                    break
                self.loop.wait(remaining / 1e9)
            if not answered:
                self.diag.count(MISSED_CYCLES)
            torque, tripped = self.gate.torque_at(stamp)
            if tripped:
                self.diag.count(WATCHDOG_TRIPS)
                self.log.warning(f"watchdog: no command for {self.p.watchdog_timeout * 1e3:.1f}"
                                 f" ms at step {k} (last command stamped {self.gate.stamp_ns}"
                                 " ns): zero torque")
            state = self.apply(k, torque)
            stamp = self.publish_state(k + 1, state)
            self.diag.tick()
            if (k + 1) % PROGRESS_EVERY_STEPS == 0:
                self.progress(k + 1, started)
        self.flush_outputs()
        self.log.info(f"realtime: done after {steps} steps"
                      + (f" (fault: {self.fault})" if self.fault else ""))
        return 0

    def run(self) -> int:
        try:
            freeze_heap()
            return self.run_lockstep() if self.p.mode == "lockstep" else self.run_realtime()
        except StopRequested:
            self.log.info("stopped")
            return 0
        except TimeoutError as exc:  # the peers did not appear within startup_timeout
            self.log.error(f"start-up: {exc}")
            print(f"{NODE_NAME}: {exc}", file=sys.stderr, flush=True)
            return EXIT_LOCKSTEP_TIMEOUT


def main(argv: list[str] | None = None) -> int:
    """Console script ``delta_simulator``."""
    return run_node(NODE_NAME, SimulatorNode, argv)


if __name__ == "__main__":
    sys.exit(main())
