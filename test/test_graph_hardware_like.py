"""The hardware-like plant over the graph (issue 15): lockstep equals headless, and the
command delay holds in realtime.

* Lockstep: ``config/robot_hardware_like.yaml`` (one-cycle command delay, current loop,
  compliant gear with backlash, Stribeck, ripple, encoder noise, 4 physics substeps) run
  by the real simulator, controller and trajectory nodes gives the headless run bit for
  bit: the simulator pairs each command with its step by stamp, then the plant queues it.
* Realtime: a probe answers every state with a torque whose value encodes the step it
  answers; with ``actuation.command_delay_steps = d`` the applied torque (the effort of
  ``/joint_states``) of state j is always a command of step j - d - 1 or older, and exactly
  that one when the answer made its step.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from faults_helpers import MS, GraphProbe, joint_state, wait_until
from graph_helpers import (
    assert_graph_equals_headless,
    graph_arrays,
    node_argv,
    run_lockstep_graph,
)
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
CODE_UNIT = 1e-4      # N m per step code of the probe's torques
CODE_RANGE = 500      # codes 1..500 (up to 0.05 N m)
PERIOD_NS = 5 * MS    # the realtime run's step
REALTIME_STEPS = 600


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    return run_lockstep_graph(tmp_path_factory.mktemp("hardware_like_lockstep"), DOMAINS, STEPS,
                              "scenario1", f"robot_config:={HARDWARE_LIKE}")


def test_hardware_like_lockstep_equals_headless(lockstep_run) -> None:
    hardware = load_robot_config(HARDWARE_LIKE)
    assert hardware.actuation.command_delay_steps == 1 and hardware.gear.stiffness
    record = run_episode("tdcfos", "scenario1", robot_cfg=hardware, max_steps=STEPS)
    assert_graph_equals_headless(graph_arrays(lockstep_run, STEPS), record)
    # The delay line is in effect: the applied torque lags the command.
    assert np.all(record.tau_applied[1] == 0.0) and np.any(record.tau[0] != 0.0)


def _stamp_coded(probe: GraphProbe, state: JointState) -> None:
    """Answer state k with a torque that encodes k (alternating sign: no net drift)."""
    step = header_stamp_ns(state) // PERIOD_NS
    level = (-1.0) ** step * CODE_UNIT * (1 + step % CODE_RANGE)
    probe.effort_pub.publish(joint_state(header_stamp_ns(state), effort=(level,) * 3))


@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    """A realtime simulator on a 5 ms step (sampling_period is a robot key): the probe in
    the test process has 5 ms to answer each state, so that on a loaded machine some of
    its answers still make their step; the plant is sluggish (gravity and Coulomb
    friction off, viscous 1 N m s/rad) and the arms hardly move."""
    logs = tmp_path_factory.mktemp("delay_realtime")
    robot = load_robot()
    robot["gravity"] = 0.0
    robot["sampling_period"] = PERIOD_NS / 1e9
    robot["friction"]["coulomb"] = 0.0
    robot["friction"]["viscous"] = 1.0
    robot["actuation"]["command_delay_steps"] = DELAY
    path = logs / "robot_delayed.yaml"
    path.write_text(yaml.safe_dump(robot))
    with lease_domain_id(DOMAINS) as domain:
        probe = GraphProbe(domain, ((qos.JOINT_STATES, JointState),), answer=_stamp_coded,
                           name="delay_probe")
        try:
            with ProcessSet(domain, logs) as procs:
                procs.start("simulator", node_argv(
                    "delta_sim.node", "mode:=realtime", f"steps:={REALTIME_STEPS}",
                    "expected_subscribers:=2", "watchdog_timeout:=0.5",
                    f"robot_config:={path}"))
                wait_until(lambda: not procs["simulator"].running(), 120, "the simulator")
                assert procs["simulator"].returncode == 0, \
                    procs["simulator"].read_log()[-3000:]
        finally:
            probe.close()
    assert not probe.errors, probe.errors
    return probe.by_stamp(qos.JOINT_STATES)


def test_command_delay_holds_in_realtime(realtime_run) -> None:
    """The effort of state j is the drive torque of step j - 1, i.e. the command the drive
    latched d steps before (before the gear's losses); its value names the step it
    answered. So
    j - (that step) is d + 1 when the answer made its step, more when it came late, and
    never less."""
    lags = []
    for stamp, state in realtime_run.items():
        code = abs(state.effort[0]) / CODE_UNIT
        if code < 0.5:
            continue                                 # zero torque: start or watchdog
        answered = round(code) - 1                   # step % CODE_RANGE of the command
        step = stamp // PERIOD_NS
        lags.append((step - answered) % CODE_RANGE)
    assert len(lags) > 0.8 * REALTIME_STEPS, len(lags)
    assert min(lags) == DELAY + 1, sorted(lags)[:20]
    assert np.mean(np.array(lags) == DELAY + 1) > 0.1  # not a lucky one-off
