"""The CDR layer's fixed layouts of the 1 kHz topics (delta_common.cdr) and the hot-topic
codecs built on them (delta_common.messages)."""

from __future__ import annotations

import math

import pytest
from geometry_msgs.msg import PointStamped
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from delta_common.cdr import (
    clock_layout,
    float_array_layout,
    graph_typestore,
    joint_state_layout,
    layout_of,
    point_stamped_layout,
    stamp_ns,
    trajectory_point_layout,
)
from delta_common.messages import (
    JOINT_NAMES,
    effort_command_codec,
    header_stamp_ns,
    joint_states_codec,
    reference_codec,
)

STAMP = 1_234_567_890_123


def test_joint_state_pack_is_what_rclpy_deserializes() -> None:
    layout = joint_state_layout(JOINT_NAMES)
    values = [0.1, 0.2, 0.3, -1.0, -2.0, -3.0, 1e-3, 2e-3, 3e-3]
    msg = deserialize_message(layout.pack(values, STAMP), JointState)
    assert list(msg.name) == list(JOINT_NAMES)
    assert [*msg.position, *msg.velocity, *msg.effort] == values
    assert header_stamp_ns(msg) == STAMP


def test_unpack_of_rclpy_bytes_and_stamp() -> None:
    layout = joint_state_layout(JOINT_NAMES, position=False, velocity=False)
    msg = JointState(name=list(JOINT_NAMES), effort=[0.5, -0.25, 1.5])
    msg.header.stamp.sec, msg.header.stamp.nanosec = 12, 345
    raw = serialize_message(msg)
    assert layout.matches(raw)
    assert layout.unpack(raw) == (0.5, -0.25, 1.5)
    assert stamp_ns(raw) == 12_000_000_345


@pytest.mark.parametrize("msg", [
    JointState(name=["joint_1", "joint_2", "joint_x"], effort=[0.0, 0.0, 0.0]),
    JointState(name=list(JOINT_NAMES), effort=[0.0, 0.0]),
    JointState(name=list(JOINT_NAMES), position=[0.0] * 3, effort=[0.0] * 3),
    JointState(name=list(JOINT_NAMES[:2]), effort=[0.0, 0.0, 0.0]),
])
def test_other_layouts_do_not_match(msg: JointState) -> None:
    layout = joint_state_layout(JOINT_NAMES, position=False, velocity=False)
    assert not layout.matches(serialize_message(msg))


def test_non_finite_values_come_through_for_the_caller_to_reject() -> None:
    layout = joint_state_layout(JOINT_NAMES, position=False, velocity=False)
    raw = serialize_message(JointState(name=list(JOINT_NAMES),
                                       effort=[math.nan, math.inf, 0.0]))
    assert layout.matches(raw)
    a, b, c = layout.unpack(raw)
    assert math.isnan(a) and math.isinf(b) and c == 0.0


def test_trajectory_point_round_trip() -> None:
    layout = trajectory_point_layout(JOINT_NAMES)
    values = [float(i) / 7 for i in range(9)]
    raw = layout.pack(values, STAMP)
    msg = deserialize_message(raw, JointTrajectory)
    point = msg.points[0]
    assert [*point.positions, *point.velocities, *point.accelerations] == values
    assert layout.matches(serialize_message(msg))
    assert layout.unpack(serialize_message(msg)) == tuple(values)
    two_points = JointTrajectory(joint_names=list(JOINT_NAMES), points=[point, point])
    assert not layout.matches(serialize_message(two_points))
    point.effort = [0.0, 0.0, 0.0]  # an array the layout holds empty
    assert not layout.matches(serialize_message(JointTrajectory(
        joint_names=list(JOINT_NAMES), points=[point])))


def test_point_clock_and_float_array() -> None:
    pose = deserialize_message(point_stamped_layout("task").pack((1.0, 2.0, 3.0), STAMP),
                               PointStamped)
    assert (pose.point.x, pose.point.y, pose.point.z) == (1.0, 2.0, 3.0)
    assert pose.header.frame_id == "task" and header_stamp_ns(pose) == STAMP
    clock = deserialize_message(clock_layout().pack((), STAMP), Clock)
    assert clock.clock.sec * 10**9 + clock.clock.nanosec == STAMP
    layout = float_array_layout(["a", "b", "c"])
    array_msg = deserialize_message(layout.pack((4.0, 5.0, 6.0)), Float64MultiArray)
    assert list(array_msg.data) == [4.0, 5.0, 6.0]
    assert array_msg.layout.dim[0].label == "a,b,c"


def test_packed_bytes_are_exact_cdr_for_strict_readers() -> None:
    """rosbags rejects bytes past the CDR end (rclpy's serialize_message leaves some)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    cases = [
        (joint_state_layout(JOINT_NAMES), "sensor_msgs/msg/JointState", 9),
        (joint_state_layout(JOINT_NAMES, position=False, velocity=False),
         "sensor_msgs/msg/JointState", 3),
        (trajectory_point_layout(JOINT_NAMES), "trajectory_msgs/msg/JointTrajectory", 9),
        (point_stamped_layout("task"), "geometry_msgs/msg/PointStamped", 3),
    ]
    for layout, type_name, n in cases:
        msg = store.deserialize_cdr(layout.pack([0.5] * n, STAMP), type_name)
        assert msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec == STAMP
    array_msg = store.deserialize_cdr(float_array_layout(["a", "b"]).pack((1.0, 2.0)),
                                      "std_msgs/msg/Float64MultiArray")
    assert list(array_msg.data) == [1.0, 2.0]
    assert store.deserialize_cdr(clock_layout().pack((), STAMP), "rosgraph_msgs/msg/Clock")


def test_layout_bytes_equal_rclpy_serialization_of_the_same_message() -> None:
    """The layouts come from the rosbags type definitions; rclpy must agree on every byte
    (alignment padding aside), else the nodes' fast path would never match."""
    values = [0.5, -0.25, 1.5]
    msg = JointState(name=list(JOINT_NAMES), effort=values)
    msg.header.stamp.sec, msg.header.stamp.nanosec = 3, 7
    raw = bytearray(serialize_message(msg))
    packed = joint_state_layout(JOINT_NAMES, position=False, velocity=False).pack(
        values, 3_000_000_007)
    padding = layout_of(packed, "sensor_msgs/msg/JointState", graph_typestore()).padding
    assert len(padding) == 7  # after frame_id ("" + NUL: 3 bytes) and after the names (4)
    for i in padding:  # rclpy leaves its padding uninitialised
        raw[i] = 0
    assert bytes(raw[:len(packed)]) == packed


# -- codecs: the fast path, the fallback and the validator of each hot topic -----------------
def _command(names=JOINT_NAMES, effort=(1.0, 2.0, 3.0), **arrays) -> bytes:
    msg = JointState(name=list(names), effort=list(effort), **arrays)
    msg.header.stamp.sec, msg.header.stamp.nanosec = 2, 5
    return serialize_message(msg)


def test_effort_command_codec_fast_path_and_fallback() -> None:
    codec = effort_command_codec()
    assert codec.decode(_command()) == (2_000_000_005, (1.0, 2.0, 3.0), None)
    # another layout (positions present) goes through the fallback and is read the same
    assert codec.decode(_command(position=[0.0] * 3)) == (2_000_000_005, (1.0, 2.0, 3.0), None)


@pytest.mark.parametrize(("raw", "reason"), [
    (_command(effort=(1.0, math.nan, 3.0)), "effort[1] is not finite (nan)"),
    (_command(effort=(1.0, 2.0, math.inf), position=[0.0] * 3), "effort[2] is not finite (inf)"),
    (_command(effort=(1.0, 2.0)), "effort has 2 values, expected 3"),
    (_command(names=("joint_1", "joint_2", "joint_x")),
     "joint names ['joint_1', 'joint_2', 'joint_x'] are not ['joint_1', 'joint_2', 'joint_3']"
     " in order"),
    (b"\x00\x01\x00\x00garbage", "cannot deserialize"),
])
def test_effort_command_codec_rejects_with_a_reason(raw: bytes, reason: str) -> None:
    _stamp, values, got = effort_command_codec().decode(raw)
    assert values is None and got is not None and got.startswith(reason)


def test_joint_states_and_reference_codecs() -> None:
    states = joint_states_codec()
    raw = states.layout.pack([0.1, 0.2, 0.3, 1, 2, 3, 4, 5, 6], STAMP)
    assert states.decode(raw) == (STAMP, (0.1, 0.2, 0.3, 4, 5, 6), None)  # q and efforts
    bridge_like = JointState(name=list(JOINT_NAMES), position=[0.1, 0.2, 0.3])  # no velocity
    assert states.decode(serialize_message(bridge_like))[1:] == ((0.1, 0.2, 0.3), None)
    with_effort = JointState(name=list(JOINT_NAMES), position=[0.1, 0.2, 0.3],
                             effort=[4.0, 5.0, 6.0])
    assert states.decode(serialize_message(with_effort))[1:] == ((0.1, 0.2, 0.3, 4, 5, 6), None)
    nan = states.layout.pack([0.1, math.nan, 0.3, 1, 2, 3, 4, 5, 6], STAMP)
    assert states.decode(nan) == (STAMP, None, "position[1] is not finite (nan)")
    inf = states.layout.pack([0.1, 0.2, 0.3, 1, 2, 3, 4, math.inf, 6], STAMP)
    assert states.decode(inf) == (STAMP, None, "effort[1] is not finite (inf)")
    reference = reference_codec()
    values = [float(i) for i in range(9)]
    assert reference.decode(reference.layout.pack(values, STAMP)) == (STAMP, tuple(values), None)
    empty = JointTrajectory(joint_names=list(JOINT_NAMES))
    assert reference.decode(serialize_message(empty))[2] == "trajectory has 0 points, expected 1"
