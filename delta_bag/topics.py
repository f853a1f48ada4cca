"""The graph's topics and message types (ARCHITECTURE.md, "Interfaces"), in one place.

The recorder records these by default, the analysis reads them by name, the replay
republishes whatever a bag holds. No rclpy import here.
"""

from __future__ import annotations

from delta_common.topic_names import (
    CLOCK,
    CLOCK_TYPE,
    CONTROLLER_STATE,
    DIAGNOSTIC_ARRAY_TYPE,
    DIAGNOSTICS,
    EFFORT_COMMAND,
    FLOAT64_ARRAY_TYPE,
    JOINT_NAMES,
    JOINT_STATE_TYPE,
    JOINT_STATES,
    MARKER_ARRAY_TYPE,
    N_JOINTS,
    PLATFORM_POSE,
    POINT_STAMPED_TYPE,
    REFERENCE,
    REFERENCE_POSE,
    ROBOT_DESCRIPTION,
    ROBOT_MARKERS,
    STRING_TYPE,
    TRACKING_ERROR,
    TRAJECTORY_TYPE,
)

__all__ = [
    "CLOCK",
    "CLOCK_TYPE",
    "CONTROLLER_STATE",
    "DIAGNOSTICS",
    "DIAGNOSTIC_ARRAY_TYPE",
    "EFFORT_COMMAND",
    "FLOAT64_ARRAY_TYPE",
    "JOINT_NAMES",
    "JOINT_STATES",
    "JOINT_STATE_TYPE",
    "MARKER_ARRAY_TYPE",
    "N_JOINTS",
    "PLATFORM_POSE",
    "POINT_STAMPED_TYPE",
    "REFERENCE",
    "REFERENCE_POSE",
    "ROBOT_DESCRIPTION",
    "ROBOT_MARKERS",
    "STRING_TYPE",
    "TRACKING_ERROR",
    "TRAJECTORY_TYPE",
]


#: Topic -> message type of every topic of ARCHITECTURE.md ("Interfaces").
#: ``/controller/state`` is a Float64MultiArray with data = stamp_s, s[3], n_hat[3], u[3]
#: (delta_control.node).
GRAPH_TOPICS: dict[str, str] = {
    JOINT_STATES: JOINT_STATE_TYPE,
    REFERENCE: TRAJECTORY_TYPE,
    EFFORT_COMMAND: JOINT_STATE_TYPE,
    CONTROLLER_STATE: FLOAT64_ARRAY_TYPE,
    PLATFORM_POSE: POINT_STAMPED_TYPE,
    REFERENCE_POSE: POINT_STAMPED_TYPE,
    DIAGNOSTICS: DIAGNOSTIC_ARRAY_TYPE,
    CLOCK: CLOCK_TYPE,
}

#: The visual topics of ``delta_visualizer`` (delta_viz.node), off the critical path:
#: ``/tracking_error`` is a Float64MultiArray with data = stamp_s, e[3], rmse[3].
VISUAL_TOPICS: dict[str, str] = {
    ROBOT_MARKERS: MARKER_ARRAY_TYPE,
    ROBOT_DESCRIPTION: STRING_TYPE,
    TRACKING_ERROR: FLOAT64_ARRAY_TYPE,
}

#: What the recorder records by default: every graph topic and the visual ones, so that
#: every bag shows the robot.
RECORDED_TOPICS: dict[str, str] = {**GRAPH_TOPICS, **VISUAL_TOPICS}

#: Layout of ``/controller/state`` data after its leading stamp: three blocks of N_JOINTS.
CONTROLLER_STATE_LAYOUT: tuple[str, ...] = ("s", "n_hat", "u")

#: ``custom_data`` keys the recorder writes into the bag metadata.
META_ROBOT = "delta.robot"
META_SCENARIO = "delta.scenario"
META_LAW = "delta.law"
ROBOT_ID = "delta_tdcfos"
