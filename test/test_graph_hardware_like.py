"""The hardware-like plant over the graph (issue 15): lockstep equals headless, and the
command delay holds in realtime.

* Lockstep: ``config/robot_hardware_like.yaml`` (one-cycle command delay, current loop,
  compliant gear with backlash, Stribeck, ripple, encoder noise, 4 physics substeps) run
  by the real simulator, controller and trajectory nodes gives the headless run bit for
  bit: the simulator pairs each command with its step by stamp, then the plant queues it.
* Realtime: a probe answers every state with a square wave of torque; with
  ``actuation.command_delay_steps = d`` the applied torque (the effort of
  ``/joint_states``) rises no earlier than d + 1 steps after the command's stamp, and
  exactly then when the command arrived in time.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from faults_helpers import MS, GraphProbe, joint_state, wait_until
from graph_helpers import STATE_TOPICS, TopicListener, node_argv
from sensor_msgs.msg import JointState

from delta_common import qos
from delta_common.config import config_path, load_robot
from delta_common.messages import header_stamp_ns
from delta_common.processes import ProcessSet, lease_domain_id
from delta_common.robot_config import load_robot_config
from delta_experiment.headless import run_episode

pytestmark = pytest.mark.nodes

HARDWARE_LIKE = config_path("robot_hardware_like")
STEPS = 400
DOMAINS = range(40, 50)
DELAY = 2
HALF_PERIOD = 40      # steps of each level of the probe's square wave
PULSE = 0.1           # N m


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    logs = tmp_path_factory.mktemp("hardware_like_lockstep")
    robot = f"robot_config:={HARDWARE_LIKE}"
    with lease_domain_id(DOMAINS) as domain:
        listener = TopicListener(domain, STATE_TOPICS)
        try:
            with ProcessSet(domain, logs) as procs:
                procs.start("controller", node_argv("delta_control.node", "law:=tdcfos"))
                procs.start("trajectory", node_argv("delta_traj.node", "scenario:=scenario1",
                                                    robot))
                listener.wait_for_publishers(["/effort_command"])
                procs.start("simulator", node_argv("delta_sim.node", f"steps:={STEPS}",
                                                   "expected_subscribers:=3",
                                                   "lockstep_timeout:=30.0", robot))
                code = procs["simulator"].wait(timeout=240)
                assert code == 0, procs["simulator"].read_log()[-3000:]
                results = procs.stop_all()
            assert all(r.clean for r in results.values()), results
        finally:
            listener.close()
    return listener


def test_hardware_like_lockstep_equals_headless(lockstep_run) -> None:
    hardware = load_robot_config(HARDWARE_LIKE)
    assert hardware.actuation.command_delay_steps == 1 and hardware.gear.stiffness
    record = run_episode("tdcfos", "scenario1", robot_cfg=hardware, max_steps=STEPS)
    stamps = [k * MS for k in range(STEPS)]
    messages = lockstep_run.messages
    states, commands = messages["/joint_states"], messages["/effort_command"]
    np.testing.assert_array_equal(np.array([states[s].position for s in stamps]), record.q)
    np.testing.assert_array_equal(np.array([commands[s].effort for s in stamps]), record.tau)
    np.testing.assert_array_equal(np.array([states[s].effort for s in stamps]),
                                  record.tau_applied)
    # The delay line is in effect: the applied torque lags the command.
    assert np.all(record.tau_applied[1] == 0.0) and np.any(record.tau[0] != 0.0)


def _square_wave(probe: GraphProbe, state: JointState) -> None:
    stamp = header_stamp_ns(state)
    level = PULSE if (stamp // MS // HALF_PERIOD) % 2 else 0.0
    probe.effort_pub.publish(joint_state(stamp, effort=(level, level, level)))


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    logs = tmp_path_factory.mktemp("delay_realtime")
    robot = load_robot()
    robot["gravity"] = 0.0
    robot["actuation"]["command_delay_steps"] = DELAY
    path = logs / "robot_delayed.yaml"
    path.write_text(yaml.safe_dump(robot))
    with lease_domain_id(DOMAINS) as domain:
        probe = GraphProbe(domain, ((qos.JOINT_STATES, JointState),), answer=_square_wave,
                           name="delay_probe")
        try:
            with ProcessSet(domain, logs) as procs:
                procs.start("simulator", node_argv(
                    "delta_sim.node", "mode:=realtime", "steps:=1200",
                    "expected_subscribers:=2", "watchdog_timeout:=0.1",
                    f"robot_config:={path}"))
                wait_until(lambda: not procs["simulator"].running(), 120, "the simulator")
                assert procs["simulator"].returncode == 0, \
                    procs["simulator"].read_log()[-3000:]
        finally:
            probe.close()
    assert not probe.errors, probe.errors
    return probe.by_stamp(qos.JOINT_STATES)


def test_command_delay_holds_in_realtime(realtime_run) -> None:
    states = realtime_run
    eta = load_robot_config().gear.efficiency
    lags = []
    for rise in range(HALF_PERIOD, 1200 - 2 * HALF_PERIOD, 2 * HALF_PERIOD):
        after = [s // MS for s in sorted(states) if s // MS > rise
                 and abs(states[s].effort[0] - eta * PULSE) < 1e-12]
        if after:
            lags.append(after[0] - rise)
    assert len(lags) >= 10, lags
    assert min(lags) == DELAY + 1, lags     # in time: applied d steps after its own step
    assert all(lag >= DELAY + 1 for lag in lags), lags
