"""The paper's experiment in one process, no DDS: the plant and a control law in a loop.

The loop order below is the contract that the lockstep graph reproduces message by
message (``test_lockstep_equals_headless``):

    state_0 = plant.reset(q0)                       # q0 = path_start_joints(...)
    for k in 0 .. n-1:
        t_k = step_time(k)                          # delta_common.timebase
        q_d, qd_d, qdd_d = reference.sample(t_k)    # trajectory node: /reference
        tau_k = law.step(state_k.q, q_d, qd_d, qdd_d,   # controller node: /effort_command
                         tau_applied=state_k.tau_drive)  # /joint_states effort
        state_{k+1} = plant.step(tau_k)             # simulator node: /joint_states
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from delta_common.config import load_scenarios
from delta_common.robot_config import RobotConfig, as_robot_config
from delta_common.timebase import step_time
from delta_control.laws import ControllerParams, make_law
from delta_control.metrics import (
    TrackingMetrics,
    chattering_total_variation,
    tracking_metrics,
)
from delta_sim.plant import DeltaPlant
from delta_traj.trajectory import JointReference, PickAndPlaceTrajectory, path_start_joints

#: Rest after the end of the path, so that settling errors are part of the record.
DEFAULT_SETTLE_S = 0.2


@dataclass
class EpisodeRecord:
    """Every sample of one run, step-aligned (row k = step k)."""

    scenario: str
    law: str
    t: NDArray[np.float64]
    q: NDArray[np.float64]          # measured (quantised) joint angles, what the controller saw
    q_true: NDArray[np.float64]
    q_d: NDArray[np.float64]
    tau: NDArray[np.float64]        # commanded joint torque
    tau_applied: NDArray[np.float64]  # gear output torque of the step that ended at row k
    tau_drive: NDArray[np.float64]  # drive torque (before gear losses) of that step: effort
    plate: NDArray[np.float64]      # true plate position, task frame
    plate_d: NDArray[np.float64]    # desired plate position
    wall_time_s: float = 0.0
    fault: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def metrics(self) -> TrackingMetrics:
        """Tracking metrics of the measured joint angles against the reference."""
        return tracking_metrics(self.q_d, self.q)

    @property
    def torque_variation(self) -> float:
        """Chattering: total variation per second of the commanded torque, mean over the
        joints (N·m/s, :func:`delta_control.metrics.chattering_total_variation`)."""
        return float(np.mean(chattering_total_variation(self.tau, float(self.t[1] - self.t[0]))))

    @property
    def steps_per_second(self) -> float:
        return len(self.t) / self.wall_time_s if self.wall_time_s > 0 else float("nan")


def run_episode(law_name: str, scenario: str, *,
                robot_cfg: RobotConfig | Mapping[str, Any] | None = None,
                scenarios_cfg: dict[str, Any] | None = None,
                params: ControllerParams | None = None, seed: int = 0,
                settle_s: float = DEFAULT_SETTLE_S, max_steps: int | None = None,
                disturbances: Mapping[str, Any] | None = None,
                initial_offset: NDArray[np.float64] | None = None,
                torque_limit: Any = "drive") -> EpisodeRecord:
    """Run one law on one scenario on the PyBullet plant; return every sample.

    ``robot_cfg`` is a :class:`RobotConfig` or a mapping shaped like ``robot.yaml`` (parsed
    here; the shipped file when None). ``initial_offset`` (rad, ``(3,)``) starts the robot
    at rest that far from the path's first point (the seeded statistics use it); ``None``
    starts it on the path. ``torque_limit``: the law's ``torque_limit`` (docs/control.md);
    ``"drive"`` (default) sets it to this plant's drive limit
    (:attr:`RobotConfig.drive_torque_limit`), as a controller configured for the robot it
    drives; None keeps ``params``'s own.
    """
    robot = as_robot_config(robot_cfg)
    scenarios_cfg = scenarios_cfg or load_scenarios()
    params = params or ControllerParams.from_ros_params_file()
    if isinstance(torque_limit, str) and torque_limit == "drive":
        params = params.replace(torque_limit=robot.drive_torque_limit)
    elif torque_limit is not None:
        params = params.replace(torque_limit=torque_limit)
    trajectory = PickAndPlaceTrajectory.from_config(scenarios_cfg, scenario)
    law = make_law(law_name, params)
    n = round((trajectory.duration + settle_s) / robot.sampling_period) + 1
    if max_steps is not None:
        n = min(n, max_steps)

    plant = DeltaPlant(robot, seed=seed, disturbances=disturbances)
    geometry = plant.geometry
    reference = JointReference(geometry, trajectory)
    q_start = path_start_joints(geometry, scenarios_cfg)
    if initial_offset is not None:
        q_start = q_start + np.asarray(initial_offset, dtype=np.float64).reshape(3)
    state = plant.reset(q_start)
    law.reset(state.q)

    t = np.empty(n)
    q = np.empty((n, 3))
    q_true = np.empty((n, 3))
    q_d = np.empty((n, 3))
    tau = np.empty((n, 3))
    tau_applied = np.empty((n, 3))
    tau_drive = np.empty((n, 3))
    plate = np.empty((n, 3))
    fault = ""
    started = time.perf_counter()
    steps = n
    for k in range(n):
        t_k = step_time(k)
        qk_d, qdk_d, qddk_d = reference.sample(t_k)
        tau_k = law.step(state.q, qk_d, qdk_d, qddk_d, tau_applied=state.tau_drive)
        t[k] = t_k
        q[k] = state.q
        q_true[k] = state.q_true
        q_d[k] = qk_d
        tau[k] = tau_k
        tau_applied[k] = state.tau_applied
        tau_drive[k] = state.tau_drive
        plate[k] = state.plate
        state = plant.step(tau_k)
        if getattr(state, "fault", ""):
            fault = f"step {k + 1}: {state.fault}"
            steps = k + 1
            break
    wall = time.perf_counter() - started
    plate_d = trajectory.cartesian(t[:steps])[0]
    plant.close() if hasattr(plant, "close") else None
    return EpisodeRecord(scenario, law_name, t[:steps], q[:steps], q_true[:steps], q_d[:steps],
                         tau[:steps], tau_applied[:steps], tau_drive[:steps], plate[:steps],
                         plate_d, wall, fault)
