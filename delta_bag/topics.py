"""The graph's topics and message types (ARCHITECTURE.md, "Interfaces"), in one place.

The recorder records these by default, the analysis reads them by name, the replay
republishes whatever a bag holds. No rclpy import here.
"""

from __future__ import annotations

from delta_common.topic_names import (
    CLOCK,
    CONTROLLER_STATE,
    DIAGNOSTICS,
    EFFORT_COMMAND,
    JOINT_STATES,
    PLATFORM_POSE,
    REFERENCE,
    REFERENCE_POSE,
)

__all__ = ["CLOCK", "CONTROLLER_STATE", "DIAGNOSTICS", "EFFORT_COMMAND", "JOINT_STATES",
           "PLATFORM_POSE", "REFERENCE", "REFERENCE_POSE"]

JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
TRAJECTORY_TYPE = "trajectory_msgs/msg/JointTrajectory"
POINT_STAMPED_TYPE = "geometry_msgs/msg/PointStamped"
FLOAT64_ARRAY_TYPE = "std_msgs/msg/Float64MultiArray"
DIAGNOSTIC_ARRAY_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"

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

#: Joint names of this robot, in order (a bag with other names is from another robot).
JOINT_NAMES: tuple[str, ...] = ("joint_1", "joint_2", "joint_3")
N_JOINTS = len(JOINT_NAMES)

#: Layout of ``/controller/state`` data after its leading stamp: three blocks of N_JOINTS.
CONTROLLER_STATE_LAYOUT: tuple[str, ...] = ("s", "n_hat", "u")

#: ``custom_data`` keys the recorder writes into the bag metadata.
META_ROBOT = "delta.robot"
META_SCENARIO = "delta.scenario"
META_LAW = "delta.law"
ROBOT_ID = "delta_tdcfos"
