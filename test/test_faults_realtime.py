"""Issue 8, item 1: SIGKILL of the controller during a realtime run, then a restart.

One realtime graph (simulator and controller ``mode:=realtime``, trajectory, and the
recorder when ``delta_bag.recorder_node`` exists) runs on the wall clock at 1 kHz. The
controller is killed with SIGKILL, left dead for 1.5 s, and started again. Measured
from message stamps, not the wall clock: the plant applies zero torque from the first
step whose newest command is older than ``watchdog_timeout`` (5 ms + at most one period
after the last command; ``/joint_states`` effort is the torque applied during the step
that ends at its stamp, and the simulator logs the stamp of the last command it had),
``/diagnostics`` counts the trip, the recorder keeps recording, and the new controller
takes over. The plant is made sluggish for this test (see :func:`fault_test_configs`).

In a second, shorter realtime run the test process is the only writer of
``/effort_command``: before a good command of the newest state's stamp it sends one rogue
command of the same stamp (the one the simulator would take), kind by kind (NaN decoded in
place, infinity, two values, an unknown joint name, a stamp 100 s ahead of the plant): the
simulator's count rises by exactly the number of each kind, and its log gives each kind's
reason (so none was accepted, or rejected for another cause)."""

from __future__ import annotations

import importlib.util
import re
import signal
import time

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from faults_helpers import (
    MS,
    GraphProbe,
    graph_probe,
    joint_state,
    logs_on_failure,
    wait_for_report,
    wait_until,
)
from graph_helpers import node_argv
from sensor_msgs.msg import JointState

from delta_common import qos
from delta_common.cdr import stamp_ns
from delta_common.config import fastdds_profile_env, load_robot, load_scenarios
from delta_common.processes import ProcessSet, lease_domain_id
from delta_sim.node import IN_THE_FUTURE, NOT_NEWER

pytestmark = [pytest.mark.nodes, pytest.mark.slow]  # a module fixture of > 20 s

WATCHDOG_S = 0.005  # the simulator's default watchdog_timeout
PERIOD_NS = MS
RUN_COMMANDS = 300  # commands before the kill (early: the robot is near its start pose)
DEAD_S = 1.5  # the controller stays dead this long (at least one /diagnostics report)
RESTART_COMMANDS = 500  # commands of the restarted controller before the end
OUTAGE_MIN_NS = 1_000 * MS  # the outage lasts the dead time plus the restart (> 1.5 s)
HAVE_RECORDER = importlib.util.find_spec("delta_bag.recorder_node") is not None
# References this many steps ahead: in realtime the controller can answer a state only if
# its reference is there, i.e. if the trajectory node is less than `lookahead` steps late
# (the default 2 is enough in lockstep, not on a loaded 2-core machine in realtime).
LOOKAHEAD = 20
HOLD_S = 60.0  # scenario 1 rests this long at its start point (a) before moving
SLUGGISH_VISCOUS = 4.0  # N*m*s/rad, instead of robot.yaml's 0.01 (see fault_test_configs)
ROGUE_REPEAT = 5  # rogue commands of each kind
#: At least this long per kind: the simulator logs one rejection per second.
KIND_SPACING_S = 1.2
#: The rogue kinds and the reason the simulator must log for each.
ROGUE_KINDS = {
    "nan": "effort[0] is not finite (nan)",
    "inf": "effort[1] is not finite (inf)",
    "length": "effort has 2 values, expected 3",
    "names": "joint names ['joint_1', 'joint_2', 'joint_X'] are not",
    "future": IN_THE_FUTURE,
}


def rogue_command(kind: str, stamp: int) -> JointState:
    """A bad /effort_command stamped ``stamp`` (the newest state's), of ``kind``."""
    ok = (0.05, -0.05, 0.05)
    if kind == "nan":
        msg = joint_state(stamp, effort=(float("nan"), 0.0, 0.0))
        msg.header.frame_id = ""  # the graph's own layout: decoded in place
        return msg
    if kind == "inf":
        return joint_state(stamp, effort=(0.0, float("inf"), 0.0))
    if kind == "length":
        return joint_state(stamp, effort=ok[:2])
    if kind == "names":
        return joint_state(stamp, effort=ok, names=("joint_1", "joint_2", "joint_X"))
    return joint_state(stamp + 100_000 * MS, effort=ok)  # 100 s ahead of the plant


def send_rogue_kinds(probe: GraphProbe) -> dict[str, int]:
    """Each kind ROGUE_REPEAT times; the simulator's rejections after each kind (from the
    first report that came after it).

    The test process is the only writer of ``/effort_command``: each rogue command goes out
    with the newest state's stamp, followed by a good command of the same stamp, so the
    rogue one always carries the stamp the simulator would take (newer than the last command
    applied, not ahead of the plant: the simulator checks the stamp first) and is rejected
    for what it holds (the future kind: for its stamp, 100 s ahead)."""
    counts: dict[str, int] = {}
    last = -1
    for i, kind in enumerate(ROGUE_KINDS):
        started = time.monotonic()
        for _ in range(ROGUE_REPEAT):
            wait_until(lambda last=last: _newest_state_stamp(probe) > last, 30, "a newer state")
            last = _newest_state_stamp(probe)
            probe.effort_pub.publish(rogue_command(kind, last))
            probe.effort_pub.publish(joint_state(last, effort=(0.0, 0.0, 0.0)))
            time.sleep(0.02)
        sent = time.monotonic()
        report = wait_for_report(
            probe, "delta_simulator",
            lambda r, t=sent, n=ROGUE_REPEAT * (i + 1):
            r.t > t + 0.05 and r.count("rejected messages") >= n, 30,
            f"the rejections of the {kind} commands")
        counts[kind] = report.count("rejected messages")
        time.sleep(max(0.0, started + KIND_SPACING_S - time.monotonic()))
    return counts


def _newest_state_stamp(probe: GraphProbe) -> int:
    store = probe.raw[qos.JOINT_STATES]
    return stamp_ns(store[-1][1]) if store else -1


@pytest.fixture(scope="module")
def realtime_rogue_run(tmp_path_factory):
    """The realtime simulator alone (zero torque, the sluggish plant holds still) and the
    test process sending the commands."""
    logs = tmp_path_factory.mktemp("faults_realtime_rogue")
    robot, scenarios = fault_test_configs(logs)
    run: dict = {}
    record = ((qos.JOINT_STATES, JointState), (qos.DIAGNOSTICS, DiagnosticArray))
    with lease_domain_id(range(95, 100)) as domain, graph_probe(domain, record) as probe, \
            ProcessSet(domain, logs, extra_env=fastdds_profile_env()) as procs, \
            logs_on_failure(procs, probe):
        procs.start("simulator", node_argv(
            "delta_sim.node", "mode:=realtime", "expected_subscribers:=1",
            f"scenarios_config:={scenarios}", f"robot_config:={robot}"))
        wait_until(lambda: probe.count(qos.JOINT_STATES) >= 200, 60, "200 states")
        run["counts"] = send_rogue_kinds(probe)
        run["alive"] = procs["simulator"].running()
        run["results"] = procs.stop_all()
        run["sim_log"] = procs["simulator"].read_log()
    return run


def fault_test_configs(folder) -> tuple[str, str]:
    """``(robot_config, scenarios_config)`` for this test, written into ``folder``.

    Zero torque lets the arms fall under gravity; from motion they swing past the 1.9 rad
    range limit (up to 1.97 rad, measured headless, docs/reliability.md), the plant then
    latches its safe state, and no restarted controller could take over. A realtime
    controller starved of CPU (answers late, watchdog zeros in between) also makes the
    arms bounce into the limits, its TDE wound up by torques it assumes were applied.
    This test is about the watchdog, its report and the restart, none of which needs
    that physics: the simulator runs a sluggish plant (gravity off, viscous joint
    friction 4 N*m*s/rad: one second of full torque moves an arm about 0.45 rad), and the
    reference holds the start pose (long initial rest). The range check has its own test
    (test_faults_lockstep.py).
    """
    robot = load_robot()
    robot["gravity"] = 0.0
    robot["friction"]["viscous"] = SLUGGISH_VISCOUS
    scenarios = load_scenarios()
    scenarios["scenarios"]["scenario1"]["initial_rest"] = HOLD_S
    paths = folder / "robot_sluggish.yaml", folder / "scenarios_hold.yaml"
    for path, cfg in zip(paths, (robot, scenarios), strict=True):
        path.write_text(yaml.safe_dump(cfg))
    return str(paths[0]), str(paths[1])


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    logs = tmp_path_factory.mktemp("faults_realtime")
    bag = logs / "bag"
    record = ((qos.JOINT_STATES, JointState), (qos.EFFORT_COMMAND, JointState),
              (qos.DIAGNOSTICS, DiagnosticArray))
    run: dict = {"bag": bag if HAVE_RECORDER else None}
    robot, scenarios = fault_test_configs(logs)
    # The graph runner's Fast DDS profile (large shared-memory buffers, docs/rosbags.md):
    # without it, a recorder starved of CPU on a loaded machine loses blocks of samples.
    env = fastdds_profile_env()
    # Its own domains (95-99): the other fault tests SIGKILL nodes in theirs, and Fast DDS
    # leaves their shared-memory ports behind; a writer that later meets such a port number
    # spends its publishes cleaning it up (seen: the simulator at 0.2x real time).
    with lease_domain_id(range(95, 100)) as domain, \
            graph_probe(domain, record) as probe:
        run["probe"] = probe
        with ProcessSet(domain, logs, extra_env=env) as procs, \
                logs_on_failure(procs, probe):
            readers = 3  # controller, trajectory, probe
            if HAVE_RECORDER:
                procs.start("recorder", node_argv("delta_bag.recorder_node",
                                                  f"bag_path:={bag}"))
                readers += 1
            procs.start("controller", node_argv("delta_control.node", "mode:=realtime"))
            procs.start("trajectory", node_argv("delta_traj.node", "scenario:=scenario1",
                                                 f"scenarios_config:={scenarios}",
                                                 f"lookahead:={LOOKAHEAD}"))
            probe.wait_for_publishers([qos.EFFORT_COMMAND])
            procs.start("simulator", node_argv(
                "delta_sim.node", "mode:=realtime", f"expected_subscribers:={readers}",
                f"watchdog_timeout:={WATCHDOG_S}", f"scenarios_config:={scenarios}",
                f"robot_config:={robot}"))
            wait_until(lambda: probe.count(qos.EFFORT_COMMAND) >= RUN_COMMANDS, 90,
                       f"{RUN_COMMANDS} commands of the first controller")
            run["t_kill"] = time.monotonic()
            procs["controller"].send_signal(signal.SIGKILL)
            run["log_at_kill"] = procs["simulator"].read_log()
            assert procs["controller"].wait(10) == -signal.SIGKILL
            time.sleep(DEAD_S)
            run["t_restart"] = time.monotonic()
            procs.start("controller_restarted",
                        node_argv("delta_control.node", "mode:=realtime"))
            wait_until(lambda: probe.count(qos.EFFORT_COMMAND, since=run["t_restart"])
                       >= RESTART_COMMANDS, 90,
                       f"{RESTART_COMMANDS} commands of the restarted controller")
            time.sleep(0.3)
            run["alive"] = {p.name: p.running() for p in procs}
            run["results"] = procs.stop_all()
            run["sim_log"] = procs["simulator"].read_log()
    return run


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _outage(run) -> tuple[dict, int, int, int]:
    """``(states, last_cmd, zero_from, end)``: states by stamp, the stamp of the killed
    controller's last command (as the probe saw it), and the outage: the first run of
    zero-effort states after it that lasts at least the dead time, ``zero_from <= stamp <
    end``. The run may have begun before that command: a command that reaches the plant
    when it is already older than the watchdog time is never applied.

    The outage is found in the states, not from the restarted controller's first command:
    the probe discovers that new publisher on its own schedule and may miss its first
    commands, which the simulator did get.
    """
    probe = run["probe"]
    states = probe.by_stamp(qos.JOINT_STATES)
    last_cmd = max(_stamp(m) for _, m in probe.messages(qos.EFFORT_COMMAND,
                                                       until=run["t_restart"]))
    zero_from = None
    for s in sorted(states):
        if s <= last_cmd:
            continue
        if np.all(np.asarray(states[s].effort) == 0.0):
            zero_from = s if zero_from is None else zero_from
        elif zero_from is not None:
            if s - zero_from >= OUTAGE_MIN_NS:
                before = [t for t in sorted(states) if t < zero_from]
                while before and np.all(np.asarray(states[before[-1]].effort) == 0.0):
                    zero_from = before.pop()
                return states, last_cmd, zero_from, s
            zero_from = None  # a short watchdog trip of the live controller: not the outage
    raise AssertionError(f"no zero-torque outage of {OUTAGE_MIN_NS / 1e9} s after the last "
                         f"command ({last_cmd} ns) followed by torque again")


def test_rogue_commands_rejected_per_kind_in_realtime(realtime_rogue_run) -> None:
    run = realtime_rogue_run
    assert run["alive"] and run["results"]["simulator"].clean, run["results"]
    counts = run["counts"]
    assert list(counts.values()) == [ROGUE_REPEAT * (i + 1) for i in range(len(ROGUE_KINDS))], \
        counts
    # Rejected for their content or stamp: each kind's first rejection is logged.
    rejections = [line for line in run["sim_log"].splitlines()
                  if "rejected /effort_command" in line]
    for kind, reason in ROGUE_KINDS.items():
        assert any(reason in line for line in rejections), (kind, rejections)
    assert not any(NOT_NEWER in line for line in rejections), rejections


def test_plant_held_before_the_kill(realtime_run) -> None:
    # Otherwise the zero torque below would be the plant's safe state, not the watchdog.
    log = realtime_run["log_at_kill"]
    assert "plant fault" not in log, "realtime graph lost the robot before the kill: " + \
        next(line for line in log.splitlines() if "plant fault" in line)


def test_every_node_survived(realtime_run) -> None:
    alive = realtime_run["alive"]
    assert alive == {name: name != "controller" for name in alive}, alive
    results = realtime_run["results"]
    assert all(r.clean for name, r in results.items() if name != "controller"), results


def _trips(log: str) -> dict[int, int]:
    """Watchdog trips the simulator logged: step -> stamp of the last command it had (ns)."""
    found = re.findall(r"watchdog: no command for [\d.]+ ms at step (\d+) \(last command "
                       r"stamped (\d+) ns\)", log)
    return {int(k): int(c) for k, c in found}


def test_zero_torque_within_watchdog(realtime_run) -> None:
    _, last_cmd, zero_from, end = _outage(realtime_run)
    # States stamped zero_from onwards carry the torque applied from step k on:
    k = (zero_from - PERIOD_NS) // PERIOD_NS
    trips = _trips(realtime_run["sim_log"])
    assert k in trips, f"no watchdog trip logged at step {k}"
    # The last command the simulator had when it tripped (the probe may miss the last
    # ones of a killed writer, being a slower reader; and a command that arrived later,
    # already older than 5 ms, was never applied: the states after it carry zero torque).
    plant_last = trips[k]
    latency_ns = k * PERIOD_NS - plant_last
    print(f"watchdog: last command stamped {plant_last / 1e6:.0f} ms (probe: "
          f"{last_cmd / 1e6:.0f} ms), zero torque applied from step {k}: {latency_ns / 1e6:.1f}"
          f" ms after it; outage of {(end - zero_from) / 1e6:.0f} ms")
    # A command older than the watchdog time is not applied: zero from the first step whose
    # command is older than 5 ms, i.e. 5 ms + at most one period after the last command.
    assert WATCHDOG_S * 1e9 < latency_ns <= WATCHDOG_S * 1e9 + PERIOD_NS


def test_trip_reported_on_diagnostics(realtime_run) -> None:
    _, _, zero_from, end = _outage(realtime_run)
    reports = realtime_run["probe"].reports("delta_simulator")
    # Placed by plant time ('steps' = plant steps so far), not by arrival.
    before = [r for r in reports if r.count("steps") * PERIOD_NS < zero_from - PERIOD_NS]
    during = [r for r in reports if zero_from <= r.count("steps") * PERIOD_NS < end]
    assert before and during, (len(before), len(during))
    first = during[0]  # its window holds the trip
    assert first.count("watchdog trips") >= before[-1].count("watchdog trips") + 1
    assert first.level == 1 and "watchdog trips" in first.message, first
    faults = [line for line in realtime_run["sim_log"].splitlines() if "plant fault" in line]
    assert all(r.count("plant faults") == 0 for r in reports), faults


def test_restarted_controller_takes_over(realtime_run) -> None:
    states, _, _, end = _outage(realtime_run)
    after = [s for s in sorted(states) if s >= end]
    driven = [s for s in after if np.any(np.asarray(states[s].effort) != 0.0)]
    print(f"after the restart: {len(driven)} of {len(after)} steps driven")
    # The plant applies torque again (commands come in time for a good part of the steps;
    # how many depends on the machine's load).
    assert len(after) >= RESTART_COMMANDS
    faults = [line for line in realtime_run["sim_log"].splitlines() if "plant fault" in line]
    assert len(driven) >= 200, (len(driven), len(after), faults)
    assert all(np.all(np.isfinite(states[s].effort)) for s in states)


@pytest.mark.skipif(not HAVE_RECORDER, reason="delta_bag.recorder_node is not available")
def test_recorder_kept_recording(realtime_run) -> None:
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    results = realtime_run["results"]
    assert results["recorder"].clean, results["recorder"]
    store = get_typestore(Stores.ROS2_JAZZY)
    stamps = []
    with Reader(realtime_run["bag"]) as reader:
        conns = [c for c in reader.connections if c.topic == qos.JOINT_STATES]
        for conn, _, raw in reader.messages(connections=conns):
            msg = store.deserialize_cdr(raw, conn.msgtype)
            if msg.header.frame_id != "rogue":
                stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    states, last_cmd, zero_from, end = _outage(realtime_run)
    stamps = np.array(sorted(stamps))
    gaps = np.diff(stamps) // PERIOD_NS - 1
    print(f"recorder: {stamps.size} /joint_states in the bag, {int(gaps.sum())} lost in "
          f"{int(np.count_nonzero(gaps))} gaps (longest {int(gaps.max(initial=0))})")
    # It recorded before the kill, through the outage and after the restart: in every
    # phase at least half of the samples the probe received.
    phases = {"before the kill": (0, last_cmd), "outage": (zero_from, end),
              "after the restart": (end, max(states) + 1)}
    for phase, (lo, hi) in phases.items():
        in_bag = np.count_nonzero((stamps >= lo) & (stamps < hi))
        received = sum(1 for s in states if lo <= s < hi)
        assert in_bag >= 0.5 * received, (phase, in_bag, received)
