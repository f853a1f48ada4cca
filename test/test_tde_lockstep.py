"""Issue 13 over the lockstep graph: the controller node feeds the law what headless does.

A saturating plant (``motor.peak_current`` 2 A: the drive gives 0.564 N·m) against a
controller that does not know it (its ``torque_limit`` is the shipped robot's 2.256 N·m):
the torque the plant reports (``/joint_states`` effort, the drive torque) is then not the
command the controller sent, and the law's ``τ_{t-L}`` depends on which of the two it
takes. The real simulator, controller and trajectory nodes give the headless run of the
same configuration bit for bit: the node hands the law the state's effort and stamp.
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from graph_helpers import STATE_TOPICS, TopicListener, node_argv

from delta_common.config import load_robot
from delta_common.processes import ProcessSet, lease_domain_id
from delta_experiment.headless import run_episode

pytestmark = pytest.mark.nodes

STEPS = 700
MS = 1_000_000
AMPS = 2.0


@pytest.fixture(scope="module")
def weak_drive(tmp_path_factory) -> tuple[dict, str]:
    robot = load_robot()
    robot["motor"]["peak_current"] = AMPS
    path = tmp_path_factory.mktemp("tde_lockstep_cfg") / "robot_2A.yaml"
    path.write_text(yaml.safe_dump(robot))
    return robot, str(path)


@pytest.fixture(scope="module")
def graph_run(tmp_path_factory, weak_drive):
    logs = tmp_path_factory.mktemp("tde_lockstep")
    robot = f"robot_config:={weak_drive[1]}"
    with lease_domain_id(range(120, 130)) as domain:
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


def test_saturated_lockstep_equals_headless_with_the_reported_torque(graph_run,
                                                                      weak_drive) -> None:
    # Headless, same configuration: the law keeps its own (shipped) torque_limit.
    record = run_episode("tdcfos", "scenario1", robot_cfg=weak_drive[0], max_steps=STEPS,
                         torque_limit=None)
    stamps = [k * MS for k in range(STEPS)]
    messages = graph_run.messages
    states, commands = messages["/joint_states"], messages["/effort_command"]
    effort = np.array([states[s].effort for s in stamps])
    tau = np.array([commands[s].effort for s in stamps])
    np.testing.assert_array_equal(np.array([states[s].position for s in stamps]), record.q)
    np.testing.assert_array_equal(tau, record.tau)
    np.testing.assert_array_equal(effort, record.tau_drive)
    # The case is the one it is meant to be: the drive clipped, the report is not the
    # command, and the law's running sum met the carry bound (where the two differ).
    limit = AMPS * 0.0235 * 12
    assert np.abs(effort).max() == pytest.approx(limit, rel=1e-12)
    assert np.abs(tau).max() > 2.0 * limit
    assert np.any(effort[1:] != tau[:-1])
