"""The graph's topic names (ARCHITECTURE.md, "Interfaces"), in one place. No rclpy import.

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
