"""Issue 8, items 2, 3 and 5: rogue traffic, a dead controller, torque and range limits.

Lockstep graphs over real DDS (deterministic whatever the load):

* ``rogue_run``: simulator, controller and trajectory run scenario 1 while a rogue node in
  the test process publishes joint states with NaN, infinity, the wrong number of values,
  unknown joint names, stamps from the past and the far future, and effort commands
  stamped in the past and the far future. Each one is rejected and counted on
  ``/diagnostics``; the run stays bit-identical to the headless run (no rogue value
  reached the physics or the law). Then the controller is SIGKILLed: the simulator stops
  after ``lockstep_timeout`` with exit status 3 and one line on stderr instead of hanging.
* ``rogue_controller_run``: the rogue node is the controller. For the first steps it
  answers each state with one bad command *of the awaited stamp* before the good one, kind
  by kind (NaN decoded in place, infinity, two values, an unknown joint name), so each is
  rejected for its content, never for its stamp; the test holds the graph between the
  kinds until the simulator's ``/diagnostics`` count shows exactly that kind's rejections,
  and the simulator's log names each kind's reason. It always commands 5 N*m, beyond the
  drives: the applied torque is the joint-side peak torque at every one of those steps
  (an accepted bad command would show), the arms leave their range, and the simulator goes
  to its safe state (zero torque) and says why (log, ``/diagnostics`` ERROR).
"""

from __future__ import annotations

import math
import signal
import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from faults_helpers import (
    MS,
    ROGUE_FRAME,
    GraphProbe,
    graph_probe,
    joint_state,
    run_cli,
    wait_for_report,
    wait_until,
)
from graph_helpers import node_argv
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState

from delta_common import qos
from delta_common.config import load_robot
from delta_common.messages import header_stamp_ns
from delta_common.processes import ProcessSet, lease_domain_id
from delta_experiment.headless import run_episode
from delta_sim.node import NOT_AWAITED

pytestmark = pytest.mark.nodes

NAN, INF = math.nan, math.inf
BAD_NAMES = ("joint_1", "joint_2", "joint_X")
FAR_FUTURE_S = 1_000_000  # seconds added to a stamp
PAST_NS = 500 * MS
ROGUE_FROM_STEP = 600  # the rogue starts once the graph runs (past stamps stay >= 0)
REPEAT = 5  # messages of each kind
LOCKSTEP_TIMEOUT_S = 8.0  # long enough that a stall of a loaded machine is no "dead controller"
COMMAND = 5.0  # N*m, the rogue controller's torque (beyond the drives' ~1.9 N*m)


def _rogue_commands(stamp: int) -> list[JointState]:
    """The /effort_command stamped off the awaited step: from the past, the far future."""
    ok = (0.1, 0.1, 0.1)
    return [
        joint_state(stamp - PAST_NS, effort=ok),
        joint_state(stamp, effort=ok, sec=stamp // 10**9 + FAR_FUTURE_S),
    ]


#: The bad /effort_command contents, in the order the rogue controller sends them (one per
#: step at the awaited stamp, REPEAT steps each), with the reason the simulator must give.
BAD_KINDS = {
    "nan": "effort[0] is not finite (nan)",
    "inf": "effort[1] is not finite (inf)",
    "length": "effort has 2 values, expected 3",
    "names": "joint names ['joint_1', 'joint_2', 'joint_X'] are not",
}
#: The unknown-name command's torque: within the drives, so that it would be applied as is
#: (not clamped to the peak like the good command) if the names were not checked.
NAMES_TORQUE = 0.3


def bad_command(kind: str, stamp: int) -> JointState:
    """The bad /effort_command of ``kind`` for the step stamped ``stamp``."""
    if kind == "nan":
        msg = joint_state(stamp, effort=(NAN, COMMAND, COMMAND))
        msg.header.frame_id = ""  # the graph's own layout: decoded in place
        return msg
    if kind == "inf":
        return joint_state(stamp, effort=(COMMAND, INF, COMMAND))
    if kind == "length":
        return joint_state(stamp, effort=(COMMAND, COMMAND))
    return joint_state(stamp, effort=(NAMES_TORQUE,) * 3, names=BAD_NAMES)


def _rogue_states(stamp: int) -> list[tuple[str, JointState]]:
    """One of each bad /joint_states and the counter it must raise in the controller."""
    q, zeros = (1.2, 1.2, 1.2), (0.0, 0.0, 0.0)
    nan_fast = joint_state(stamp + 1, position=(NAN, 1.2, 1.2), velocity=zeros, effort=zeros)
    nan_fast.header.frame_id = ""  # the simulator's layout: decoded in place
    return [
        ("rejected", nan_fast),
        ("rejected", joint_state(stamp, position=q, velocity=(INF, 0.0, 0.0))),
        ("rejected", joint_state(stamp, position=(1.2, 1.2))),
        ("rejected", joint_state(stamp, position=q, names=BAD_NAMES)),
        ("stale", joint_state(stamp - PAST_NS, position=q)),
        ("far future", joint_state(stamp, position=q, sec=stamp // 10**9 + FAR_FUTURE_S)),
    ]


def is_rogue(msg: JointState) -> bool:
    """Rogue traffic: marked, or stamped off the plant's 1 ms grid."""
    return msg.header.frame_id == ROGUE_FRAME or header_stamp_ns(msg) % MS != 0


class Rogue:
    """Sends one rogue message per plant state, every kind REPEAT times, then stops."""

    def __init__(self) -> None:
        stamp = ROGUE_FROM_STEP * MS
        self.plan = [("command", m) for m in _rogue_commands(stamp)] + \
            [("state", m) for _, m in _rogue_states(stamp)]
        self.sent = 0
        self.armed = False  # set once the rogue publishers have matched their readers
        self.expected = {"sim rejected": 0, "ctl rejected": 0, "ctl stale": 0,
                         "traj rejected": 0}

    @property
    def done(self) -> bool:
        return self.sent == len(self.plan) * REPEAT

    def __call__(self, probe: GraphProbe, state: JointState) -> None:
        stamp = header_stamp_ns(state)
        if not self.armed or stamp < ROGUE_FROM_STEP * MS or self.done:
            return
        kind_index = self.sent % len(self.plan)
        commands, states = _rogue_commands(stamp), _rogue_states(stamp)
        if kind_index < len(commands):
            probe.effort_pub.publish(commands[kind_index])
            self.expected["sim rejected"] += 1
        else:
            counter, msg = states[kind_index - len(commands)]
            probe.state_pub.publish(msg)
            if counter == "stale":
                self.expected["ctl stale"] += 1
            else:  # bad content, or a stamp from the far future
                self.expected["ctl rejected"] += 1
            if counter == "far future":
                self.expected["traj rejected"] += 1
        self.sent += 1


@pytest.fixture(scope="module")
def rogue_run(tmp_path_factory):
    logs = tmp_path_factory.mktemp("faults_rogue")
    record = ((qos.JOINT_STATES, JointState), (qos.EFFORT_COMMAND, JointState),
              (qos.DIAGNOSTICS, DiagnosticArray))
    rogue = Rogue()
    run: dict = {"rogue": rogue}
    with lease_domain_id(range(85, 90)) as domain, \
            graph_probe(domain, record, answer=rogue) as probe:
        run["probe"] = probe
        with ProcessSet(domain, logs) as procs:
            procs.start("controller", node_argv("delta_control.node", "law:=tdcfos"))
            procs.start("trajectory", node_argv("delta_traj.node", "scenario:=scenario1"))
            # The controller's command publisher (the probe's own is the other one).
            probe.wait_for_publishers([qos.EFFORT_COMMAND], count=2)
            procs.start("simulator", node_argv(
                "delta_sim.node", "expected_subscribers:=3",
                f"lockstep_timeout:={LOCKSTEP_TIMEOUT_S}"))
            # Readers of the rogue: simulator (+ own recorder), controller and
            # trajectory (+ own recorder and answer subscription).
            probe.wait_for_readers(commands=2, states=4)
            rogue.armed = True
            wait_until(lambda: rogue.done, 120, "the rogue traffic")
            expected = dict(rogue.expected)
            run["expected"] = expected
            # Reports carry totals: wait for the ones that hold every rogue message.
            for node, key, label in (
                    ("delta_simulator", "rejected messages", "sim rejected"),
                    ("delta_controller", "rejected messages", "ctl rejected"),
                    ("delta_controller", "stale messages", "ctl stale"),
                    ("delta_trajectory", "rejected messages", "traj rejected")):
                wait_for_report(probe, node, lambda r, key=key, n=expected[label]:
                                r.count(key) >= n, 60, f"{node} {key} >= {expected[label]}")
            run["reports"] = {n: probe.reports(n)[-1] for n in
                              ("delta_simulator", "delta_controller", "delta_trajectory")}
            run["alive"] = {p.name: p.running() for p in procs}
            # Item 2: the controller dies in the middle of a lockstep run.
            procs["controller"].send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
            run["sim_code"] = procs["simulator"].wait(LOCKSTEP_TIMEOUT_S + 30)
            run["sim_exit_after_s"] = time.monotonic() - t_kill
            run["sim_log"] = procs["simulator"].read_log()
            run["trajectory_alive"] = procs["trajectory"].running()
            run["results"] = procs.stop_all()
    return run


def test_every_rogue_message_rejected_and_counted(rogue_run) -> None:
    expected, reports = rogue_run["expected"], rogue_run["reports"]
    assert expected["sim rejected"] == 2 * REPEAT
    assert expected["ctl rejected"] + expected["ctl stale"] == 6 * REPEAT
    sim, ctl, traj = (reports[n] for n in ("delta_simulator", "delta_controller",
                                           "delta_trajectory"))
    # Exactly: nothing else of the graph is rejected in a lockstep run.
    assert sim.count("rejected messages") == expected["sim rejected"]
    assert ctl.count("rejected messages") == expected["ctl rejected"]
    assert ctl.count("stale messages") == expected["ctl stale"]
    assert traj.count("rejected messages") == expected["traj rejected"]
    assert sim.count("plant faults") == 0 and ctl.count("law errors") == 0
    assert "rejected /effort_command" in rogue_run["sim_log"]


def test_no_node_crashed(rogue_run) -> None:
    assert all(rogue_run["alive"].values()), rogue_run["alive"]
    assert rogue_run["trajectory_alive"]
    results = rogue_run["results"]
    assert results["trajectory"].clean, results
    assert "Traceback" not in rogue_run["sim_log"]


def test_rogue_traffic_changed_nothing(rogue_run) -> None:
    """Every state finite, and the run equals the headless run bit for bit."""
    probe = rogue_run["probe"]
    states = {header_stamp_ns(m): m for _, m in probe.messages(qos.JOINT_STATES)
              if not is_rogue(m)}
    steps = len(states)
    assert sorted(states) == [k * MS for k in range(steps)]  # none lost, none twice
    assert steps > ROGUE_FROM_STEP + 100
    values = np.array([[*m.position, *m.velocity, *m.effort] for m in states.values()])
    assert np.all(np.isfinite(values))
    record = run_episode("tdcfos", "scenario1", max_steps=steps)
    n = len(record.q)
    q_graph = np.array([states[k * MS].position for k in range(n)])
    tau_drive = np.array([states[k * MS].effort for k in range(n)])  # effort = drive torque
    assert np.abs(q_graph - record.q).max() < 1e-9
    assert np.abs(tau_drive - record.tau_drive).max() < 1e-9


def test_dead_controller_stops_lockstep_simulator(rogue_run) -> None:
    assert rogue_run["sim_code"] == 3, rogue_run["sim_log"][-2000:]
    print(f"simulator exited {rogue_run['sim_exit_after_s']:.2f} s after the kill")
    assert LOCKSTEP_TIMEOUT_S - 0.5 < rogue_run["sim_exit_after_s"] < LOCKSTEP_TIMEOUT_S + 20
    lines = [line for line in rogue_run["sim_log"].splitlines()
             if line.startswith("delta_simulator: ")]
    assert len(lines) == 1, lines
    assert "no /effort_command for step" in lines[0] and f"{LOCKSTEP_TIMEOUT_S}" in lines[0]
    print(lines[0])
    assert "Traceback" not in rogue_run["sim_log"]


def test_simulator_without_controller_stops_at_startup() -> None:
    """A controller that never came up: the simulator gives up after startup_timeout."""
    with lease_domain_id(range(85, 90)) as domain:
        code, out, err = run_cli(node_argv("delta_sim.node", "startup_timeout:=2.0"), domain)
    assert code == 3, (code, err[-2000:])
    lines = [line for line in err.splitlines() if line.startswith("delta_simulator: ")]
    assert lines == ["delta_simulator: no peers within 2.0 s on: /joint_states, "
                     "/effort_command"], err
    assert "Traceback" not in out + err


# -- item 5, and bad commands at the awaited stamp ---------------------------------------------
#: Steps of one kind: REPEAT steps answered with a bad command before the good one, then one
#: step held unanswered (the graph waits, then reports: see RogueController).
KIND_STEPS = REPEAT + 1
BAD_STEPS = KIND_STEPS * len(BAD_KINDS)
#: How long the held step waits: more than the simulator's report period (1 s) and its
#: rejection-log throttle (1 s), so its next step reports, and each kind's first
#: rejection is logged.
HOLD_S = 1.2


def peak_drive_torque(robot: dict) -> float:
    """Peak drive torque at the joint, before the gear's losses: i_peak * K_t * N (what
    /joint_states effort reports, delta_sim.actuator; the gear delivers eta times that)."""
    motor, gear = robot["motor"], robot["gear"]
    return motor["peak_current"] * motor["torque_constant"] * gear["ratio"]


def bad_kind_of_step(k: int) -> str | None:
    """The kind of bad command step ``k`` gets before its good one (None: none)."""
    if not 1 <= k <= BAD_STEPS or k % KIND_STEPS == 0:
        return None
    return list(BAD_KINDS)[(k - 1) // KIND_STEPS]


class RogueController:
    """Answers every state with COMMAND on every joint. Steps 1..BAD_STEPS go kind by
    kind: REPEAT steps get one bad command of the awaited stamp first, then one step is
    held unanswered until :meth:`release` (the simulator waits; more than a report period
    later, the step after the release publishes its report, which holds exactly the
    rejections made so far)."""

    def __init__(self) -> None:
        self.held: tuple[GraphProbe, JointState] | None = None
        self.released: set[int] = set()
        self.lock = threading.Lock()

    def __call__(self, probe: GraphProbe, state: JointState) -> None:
        k = header_stamp_ns(state) // MS
        if 1 <= k <= BAD_STEPS and k % KIND_STEPS == 0 and k not in self.released:
            with self.lock:
                self.held = (probe, state)
            return
        self.answer(probe, state)

    @staticmethod
    def answer(probe: GraphProbe, state: JointState) -> None:
        stamp = header_stamp_ns(state)
        kind = bad_kind_of_step(stamp // MS)
        if kind is not None:
            probe.effort_pub.publish(bad_command(kind, stamp))
        probe.effort_pub.publish(joint_state(stamp, effort=(COMMAND,) * 3))

    def release(self) -> None:
        """Answer the held state (from the test's thread: the graph waits for it)."""
        with self.lock:
            assert self.held is not None
            probe, state = self.held
            self.held = None
            self.released.add(header_stamp_ns(state) // MS)
        self.answer(probe, state)


@pytest.fixture(scope="module")
def rogue_controller_run(tmp_path_factory):
    logs = tmp_path_factory.mktemp("faults_limits")
    record = ((qos.JOINT_STATES, JointState), (qos.DIAGNOSTICS, DiagnosticArray))
    rogue = RogueController()
    run: dict = {"counts": {}}
    with lease_domain_id(range(85, 90)) as domain, \
            graph_probe(domain, record, answer=rogue) as probe:
        run["probe"] = probe
        with ProcessSet(domain, logs) as procs:
            procs.start("simulator", node_argv("delta_sim.node", "expected_subscribers:=1",
                                               "startup_settle:=0.5"))
            for kind in BAD_KINDS:
                wait_until(lambda: rogue.held is not None, 90, f"the end of kind {kind}")
                time.sleep(HOLD_S)
                released_at = time.monotonic()
                rogue.release()
                report = wait_for_report(probe, "delta_simulator",
                                         lambda r, t=released_at: r.t > t, 30,
                                         f"the report after kind {kind}")
                run["counts"][kind] = report.count("rejected messages")
            run["error"] = wait_for_report(probe, "delta_simulator",
                                           lambda r: r.level == 2, 90,
                                           "an ERROR report of the simulator")
            wait_until(lambda: probe.answered > 300, 60, "300 steps")
            run["alive"] = procs["simulator"].running()
            run["results"] = procs.stop_all()
            run["sim_log"] = procs["simulator"].read_log()
    return run


def test_bad_commands_at_the_awaited_stamp_rejected_per_kind(rogue_controller_run) -> None:
    run = rogue_controller_run
    # Counts after each kind: exactly REPEAT more each time.
    assert list(run["counts"].values()) == [REPEAT * (i + 1) for i in range(len(BAD_KINDS))], \
        run["counts"]
    # Rejected for their content (the simulator logs the first rejection of each kind).
    rejections = [line for line in run["sim_log"].splitlines()
                  if "rejected /effort_command" in line]
    for kind, reason in BAD_KINDS.items():
        assert any(reason in line for line in rejections), (kind, rejections)
    assert not any(NOT_AWAITED in line for line in rejections), rejections
    # None was applied: the torque of each of those steps is the good command's (clamped).
    peak = peak_drive_torque(load_robot())
    states = run["probe"].by_stamp(qos.JOINT_STATES)
    applied = np.array([states[(k + 1) * MS].effort for k in range(1, BAD_STEPS + 1)])
    assert np.abs(applied - peak).max() < 1e-9, applied


def test_torque_clamped_to_motor_limit(rogue_controller_run) -> None:
    peak = peak_drive_torque(load_robot())
    assert 2.25 < peak < 2.26  # 8 A * 0.0235 N*m/A * 12
    states = rogue_controller_run["probe"].by_stamp(qos.JOINT_STATES)
    effort = np.array([m.effort for m in states.values()])
    assert np.all(np.isfinite(effort))
    assert np.abs(effort).max() <= peak + 1e-12
    # The 5 N*m command was applied as the peak torque (the drive's current limit).
    assert np.isclose(np.abs(effort).max(), peak, rtol=0, atol=1e-9)


def test_joint_range_fault_gives_safe_state(rogue_controller_run) -> None:
    run = rogue_controller_run
    assert run["alive"] and run["results"]["simulator"].clean, run["results"]
    error = run["error"]
    print(f"simulator: {error.message}")
    assert error.message.startswith("safe state (zero torque): step ")
    assert "above its upper limit 1.9 rad" in error.message
    assert error.count("plant faults") == 1
    # The bad command of each of the first steps was rejected, nothing else.
    assert error.count("rejected messages") == REPEAT * len(BAD_KINDS)
    log_lines = [line for line in run["sim_log"].splitlines() if "plant fault" in line]
    assert len(log_lines) == 1 and "[ERROR]" in log_lines[0], log_lines
    fault_step = int(error.message.split("step ")[1].split(":")[0])
    states = run["probe"].by_stamp(qos.JOINT_STATES)
    after = [s for s in sorted(states) if s > fault_step * MS]
    before = [s for s in sorted(states) if BAD_STEPS * MS < s <= fault_step * MS]
    assert len(after) > 200 and before
    # Driven up to the fault, zero torque from then on while 5 N*m keep being commanded.
    assert all(np.all(np.asarray(states[s].effort) != 0.0) for s in before)
    assert all(np.all(np.asarray(states[s].effort) == 0.0) for s in after)


def test_rogue_messages_serialise_as_intended() -> None:
    """The fast-path rogue messages really have the graph's layout (else they would only
    test the deserialising fallback)."""
    from delta_common.messages import effort_command_codec, joint_states_codec

    state_layout = joint_states_codec().layout
    command_layout = effort_command_codec().layout
    assert command_layout.matches(serialize_message(bad_command("nan", ROGUE_FROM_STEP * MS)))
    assert state_layout.matches(serialize_message(_rogue_states(ROGUE_FROM_STEP * MS)[0][1]))
    assert not command_layout.matches(serialize_message(bad_command("inf", ROGUE_FROM_STEP * MS)))
