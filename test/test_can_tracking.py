"""Scenario 1 through controller -> bridge core -> CAN (virtual bus) -> simulated drives.

The TDCFOS law (paper gains, config/controller.yaml) answers each SYNC sample of the
bridge; the drives run the independent-joint model or the PyBullet plant. The chain is
stepped cycle by cycle (delta_can.loop), so the result does not depend on machine load.
"""

from __future__ import annotations

import numpy as np
import pytest

from delta_can.bridge import BridgeState
from delta_can.loop import CanLoop
from delta_common.config import load_robot, load_scenarios
from delta_common.timebase import step_time
from delta_control.laws import ControllerParams, make_law
from delta_traj.kinematics import DeltaGeometry
from delta_traj.trajectory import JointReference, PickAndPlaceTrajectory

#: Bound on the joint tracking error over the whole scenario (rad). Seen: 0.28 mrad with
#: the independent-joint drives, 0.55 mrad with PyBullet (headless PyBullet: 0.26 mrad).
MAX_TRACKING_ERROR = 2e-3
SETTLE_STEPS = 200


@pytest.mark.slow  # a whole scenario through the CAN chain, ~2.5 s per plant
@pytest.mark.parametrize("plant_name", ["independent", "pybullet"])
def test_scenario1_tracks_through_the_can_chain(plant_name: str) -> None:
    robot = load_robot()
    geometry = DeltaGeometry.from_config(robot)
    trajectory = PickAndPlaceTrajectory.from_config(load_scenarios(), "scenario1")
    reference = JointReference(geometry, trajectory)
    plant = None
    if plant_name == "pybullet":
        from delta_can.drive_model import PyBulletPlantAdapter

        plant = PyBulletPlantAdapter(robot)
    q0 = reference.sample(0.0)[0]
    law = make_law("tdcfos", ControllerParams.from_ros_params_file())
    with CanLoop(robot, plant=plant, q0=q0) as chain:
        feedback = chain.run_until_running()
        law.reset(feedback.position)
        n = round(trajectory.duration / 0.001) + SETTLE_STEPS
        errors = np.empty((n, 3))
        for k in range(n):
            q_d, qd_d, qdd_d = reference.sample(step_time(k))
            errors[k] = feedback.position - q_d
            tau = law.step(feedback.position, q_d, qd_d, qdd_d)
            next_feedback = chain.step(tau)
            assert next_feedback is not None, f"no feedback at step {k}"
            feedback = next_feedback
        status = chain.bridge.status()
    assert status.state is BridgeState.RUNNING and status.trips == 0
    assert status.commands_rejected == 0 and status.incomplete_cycles == 0
    worst = np.abs(errors).max(axis=0)
    assert np.all(worst < MAX_TRACKING_ERROR), f"max |e| per joint {worst} rad"
    # The robot really moved along the path (not a trivially small trajectory).
    span = np.ptp(np.array([reference.sample(step_time(k))[0] for k in range(0, n, 50)]),
                  axis=0)
    assert np.all(span > 20 * MAX_TRACKING_ERROR)
