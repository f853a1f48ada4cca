"""The graph's topic names and joint names (ARCHITECTURE.md, "Interfaces"), in one place.
No rclpy import.

Re-exported by :mod:`delta_common.qos` (with their QoS profiles) and
:mod:`delta_bag.topics` (with their message types).
"""

JOINT_STATES = "/joint_states"
REFERENCE = "/reference"
EFFORT_COMMAND = "/effort_command"
CONTROLLER_STATE = "/controller/state"
PLATFORM_POSE = "/platform_pose"
REFERENCE_POSE = "/reference_pose"
DIAGNOSTICS = "/diagnostics"
CLOCK = "/clock"
# Visual topics (delta_viz), off the 1 kHz critical path.
ROBOT_MARKERS = "/robot_markers"
ROBOT_DESCRIPTION = "/robot_description"
TRACKING_ERROR = "/tracking_error"

JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
TRAJECTORY_TYPE = "trajectory_msgs/msg/JointTrajectory"
POINT_STAMPED_TYPE = "geometry_msgs/msg/PointStamped"
FLOAT64_ARRAY_TYPE = "std_msgs/msg/Float64MultiArray"
DIAGNOSTIC_ARRAY_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
MARKER_ARRAY_TYPE = "visualization_msgs/msg/MarkerArray"
STRING_TYPE = "std_msgs/msg/String"

#: Joint names of this robot, in order (``/joint_states``, ``/effort_command``,
#: ``/reference``; a bag with other names is from another robot).
JOINT_NAMES: tuple[str, ...] = ("joint_1", "joint_2", "joint_3")
N_JOINTS = len(JOINT_NAMES)
