"""How much command delay the paper-gain TDCFOS tolerates: headless scenario 1 on the PyBullet
plant with the command held back (docs/can_bridge.md, "End to end").

``late``: in a random share of the steps the command arrives after the step began, so the
previous one acts (what a realtime loop that misses its period does); ``delay``: every
command acts d steps late. Prints the RMSE norm of each case (rad).

    .venv/bin/python -m delta_bench.command_delay
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from delta_common.config import load_scenarios
from delta_common.robot_config import load_robot_config
from delta_common.timebase import step_time
from delta_control.laws import ControllerParams, make_law
from delta_sim.plant import DeltaPlant
from delta_traj.kinematics import DeltaGeometry
from delta_traj.trajectory import JointReference, PickAndPlaceTrajectory, path_start_joints


def run(late_share: float = 0.0, delay: int = 0, scenario: str = "scenario1",
        seed: int = 0, settle_s: float = 0.2) -> str:
    """RMSE norm (as text, or the plant fault) of one run."""
    robot, scenarios = load_robot_config(), load_scenarios()
    geometry = DeltaGeometry.from_config(robot)
    trajectory = PickAndPlaceTrajectory.from_config(scenarios, scenario)
    reference = JointReference(geometry, trajectory)
    plant = DeltaPlant(robot)
    state = plant.reset(path_start_joints(geometry, scenarios))
    law = make_law("tdcfos", ControllerParams.from_ros_params_file())
    law.reset(state.q)
    rng = np.random.default_rng(seed)
    queue = [np.zeros(3)] * delay
    applied = np.zeros(3)
    errors = []
    for k in range(round((trajectory.duration + settle_s) / 1e-3) + 1):
        q_d, qd_d, qdd_d = reference.sample(step_time(k))
        tau = law.step(state.q, q_d, qd_d, qdd_d)
        errors.append(state.q - q_d)
        queue.append(tau)
        due = queue.pop(0)
        if rng.random() >= late_share:
            applied = due  # in time: acts over this step
        state = plant.step(applied)
        if late_share:
            applied = due  # late: acts from the next step on
        if getattr(state, "fault", ""):
            return f"plant fault at step {k}: {state.fault}"
    e = np.asarray(errors)
    return f"{float(np.linalg.norm(np.sqrt(np.mean(e * e, axis=0)))):.3e}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="scenario1")
    args = parser.parse_args(argv)
    for share in (0.0, 0.05, 0.2, 0.5, 1.0):
        print(f"late in {share:4.0%} of the steps: RMSE norm {run(share, 0, args.scenario)} rad")
    for delay in (1, 2, 3):
        print(f"every command {delay} step(s) late: RMSE norm {run(0.0, delay, args.scenario)}"
              " rad")
    return 0


if __name__ == "__main__":
    sys.exit(main())
