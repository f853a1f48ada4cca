"""The lockstep graph over real DDS reproduces the headless run bit for bit (issue 4)."""

from __future__ import annotations

import numpy as np
import pytest
from graph_helpers import STATE_TOPICS, TopicListener, node_argv

from delta_common.processes import ProcessSet, lease_domain_id
from delta_experiment.headless import run_episode

STEPS = 1200
pytestmark = pytest.mark.nodes


@pytest.fixture(scope="module")
def graph_run(tmp_path_factory):
    logs = tmp_path_factory.mktemp("lockstep_logs")
    with lease_domain_id(range(70, 80)) as domain:
        listener = TopicListener(domain, STATE_TOPICS)
        try:
            with ProcessSet(domain, logs) as procs:
                procs.start("controller", node_argv("delta_control.node", "law:=tdcfos"))
                procs.start("trajectory", node_argv("delta_traj.node", "scenario:=scenario2"))
                listener.wait_for_publishers(["/effort_command"])
                procs.start("simulator", node_argv("delta_sim.node", f"steps:={STEPS}",
                                                   "expected_subscribers:=3",
                                                   "lockstep_timeout:=30.0"))
                code = procs["simulator"].wait(timeout=240)
                assert code == 0, procs["simulator"].read_log()[-3000:]
                for name in ("controller", "trajectory"):
                    assert procs[name].running(), procs[name].read_log()[-3000:]
                results = procs.stop_all()
            assert all(r.clean for r in results.values()), results
        finally:
            listener.close()
    return listener


def test_every_step_published_once_and_answered_once(graph_run) -> None:
    messages = graph_run.messages
    states, commands = messages["/joint_states"], messages["/effort_command"]
    assert sorted(states) == [k * 1_000_000 for k in range(STEPS + 1)]
    # The controller may also answer the final state, which the simulator no longer awaits
    # (a race with the shutdown), but never a step twice.
    answered = {k * 1_000_000 for k in range(STEPS)}
    assert answered <= set(commands) <= answered | {STEPS * 1_000_000}
    assert graph_run.counts["/joint_states"] == STEPS + 1
    assert graph_run.counts["/effort_command"] == len(commands)


def test_lockstep_equals_headless(graph_run) -> None:
    record = run_episode("tdcfos", "scenario2", max_steps=STEPS)
    stamps = [k * 1_000_000 for k in range(STEPS)]
    messages = graph_run.messages
    states = messages["/joint_states"]
    q_graph = np.array([states[s].position for s in stamps])
    tau_drive_graph = np.array([states[s].effort for s in stamps])  # effort = drive torque
    tau_graph = np.array([messages["/effort_command"][s].effort for s in stamps])
    poses = messages["/platform_pose"]
    plate_graph = np.array([[poses[s].point.x, poses[s].point.y, poses[s].point.z]
                            for s in stamps])
    assert np.abs(q_graph - record.q).max() < 1e-9
    assert np.abs(tau_graph - record.tau).max() < 1e-9
    assert np.abs(tau_drive_graph - record.tau_drive).max() < 1e-9
    assert np.abs(plate_graph - record.plate).max() < 1e-9
    # The run moved: the comparison is not between two robots at rest.
    assert np.ptp(record.q, axis=0).max() > 0.05
