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
from graph_helpers import assert_graph_equals_headless, graph_arrays, run_lockstep_graph

from delta_common.config import load_robot
from delta_experiment.headless import run_episode

pytestmark = pytest.mark.nodes

STEPS = 700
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
    return run_lockstep_graph(tmp_path_factory.mktemp("tde_lockstep"), range(120, 130), STEPS,
                              "scenario1", f"robot_config:={weak_drive[1]}")


def test_saturated_lockstep_equals_headless_with_the_reported_torque(graph_run,
                                                                      weak_drive) -> None:
    # Headless, same configuration: the law keeps its own (shipped) torque_limit.
    record = run_episode("tdcfos", "scenario1", robot_cfg=weak_drive[0], max_steps=STEPS,
                         torque_limit=None)
    graph = graph_arrays(graph_run, STEPS)
    assert_graph_equals_headless(graph, record)
    effort, tau = graph.tau_drive, graph.tau
    # The case is the one it is meant to be: the drive clipped, the report is not the
    # command, and the law's running sum met the carry bound (where the two differ).
    limit = AMPS * 0.0235 * 12
    assert np.abs(effort).max() == pytest.approx(limit, rel=1e-12)
    assert np.abs(tau).max() > 2.0 * limit
    assert np.any(effort[1:] != tau[:-1])
