"""The graph's hot-topic codecs and the validators of its messages. Uses rclpy.

Messages (ARCHITECTURE.md, "Interfaces"): ``sensor_msgs/JointState`` (``/joint_states``,
``/effort_command``; names :data:`JOINT_NAMES`), ``trajectory_msgs/JointTrajectory`` with
one point (``/reference``), ``geometry_msgs/PointStamped`` (poses),
``std_msgs/Float64MultiArray`` (``/controller/state``), ``rosgraph_msgs/Clock``. Stamps are
integer nanoseconds converted only through :mod:`delta_common.timebase`.

One :class:`TopicCodec` per hot topic (:func:`joint_states_codec`,
:func:`effort_command_codec`, :func:`reference_codec`) is what every node uses, the
simulator, the controller and the CAN bridge alike: its :class:`~delta_common.cdr.FixedLayout`
packs what a node publishes and reads what it takes in place; bytes of any other layout (a
rogue writer, a bridge without velocities) fall back to ``deserialize_message`` and the
topic's validator. :meth:`TopicCodec.decode` gives ``(stamp_ns, values, reason)``; ``reason``
is the one-line cause of a rejection (then ``values`` is None), which a node counts in its
diagnostics instead of acting on the message.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable, Sequence
from typing import Any

from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from delta_common.cdr import (
    FixedLayout,
    clock_layout,
    float_array_layout,
    joint_state_layout,
    point_stamped_layout,
    stamp_ns,
    trajectory_point_layout,
)
from delta_common.timebase import join_stamp, split_stamp
from delta_common.topic_names import JOINT_NAMES, N_JOINTS

__all__ = [
    "JOINT_NAMES", "N_JOINTS", "TopicCodec", "clock_layout", "effort_command_codec",
    "effort_command_problem", "float_array_layout", "header_stamp_ns", "joint_state_problem",
    "joint_states_codec", "names_problem", "point_stamped_layout", "reference_codec",
    "set_stamp", "trajectory_problem", "vector_problem",
]


# -- stamps of message objects ----------------------------------------------------------------
def set_stamp(stamp: Time, stamp_ns_value: int) -> None:
    """Write integer nanoseconds into a ``builtin_interfaces/Time`` in place."""
    if stamp_ns_value < 0:
        raise ValueError(f"negative stamp {stamp_ns_value} ns")
    stamp.sec, stamp.nanosec = split_stamp(stamp_ns_value)


def header_stamp_ns(msg: Any) -> int:
    """Integer nanoseconds of ``msg.header.stamp``."""
    stamp = msg.header.stamp
    return join_stamp(stamp.sec, stamp.nanosec)


# -- validators: a one-line reason for rejection, or None ---------------------------------
def vector_problem(values: Any, label: str, n: int = N_JOINTS) -> str | None:
    """Why ``values`` is not ``n`` finite floats (None if it is)."""
    if len(values) != n:
        return f"{label} has {len(values)} values, expected {n}"
    return first_non_finite(values, label)


def first_non_finite(values: Sequence[float], label: str) -> str | None:
    """Why ``values`` are not all finite: the first one that is not (None if they are)."""
    for i, value in enumerate(values):
        if not math.isfinite(value):
            return f"{label}[{i}] is not finite ({value})"
    return None


def names_problem(names: Sequence[str], expected: Sequence[str] = JOINT_NAMES) -> str | None:
    """Why ``names`` are not exactly ``expected`` in order (None if they are)."""
    if len(names) != len(expected) or any(a != b for a, b in zip(names, expected, strict=True)):
        return f"joint names {list(names)} are not {list(expected)} in order"
    return None


def joint_state_problem(
    msg: JointState,
    *,
    names: Sequence[str] = JOINT_NAMES,
    fields: Sequence[str] = ("position", "velocity"),
) -> str | None:
    """Why a ``/joint_states`` sample must be rejected (None if acceptable).

    ``fields`` lists the arrays that must hold one finite value per joint; the others may
    be empty, or else must hold one finite value per joint too.
    """
    reason = names_problem(msg.name, names)
    if reason:
        return reason
    n = len(names)
    for label in ("position", "velocity", "effort"):
        values = getattr(msg, label)
        if label in fields or len(values):
            reason = vector_problem(values, label, n)
            if reason:
                return reason
    return None


def effort_command_problem(msg: JointState, names: Sequence[str] = JOINT_NAMES) -> str | None:
    """Why an ``/effort_command`` must be rejected (None if acceptable): needs efforts."""
    return joint_state_problem(msg, names=names, fields=("effort",))


def trajectory_problem(msg: JointTrajectory, names: Sequence[str] = JOINT_NAMES) -> str | None:
    """Why a ``/reference`` must be rejected: one point, names in order, finite q, q̇, q̈."""
    reason = names_problem(msg.joint_names, names)
    if reason:
        return reason
    if len(msg.points) != 1:
        return f"trajectory has {len(msg.points)} points, expected 1"
    point = msg.points[0]
    n = len(names)
    for label in ("positions", "velocities", "accelerations"):
        reason = vector_problem(getattr(point, label), label, n)
        if reason:
            return reason
    return None


# -- the hot-topic codecs ------------------------------------------------------------------------
Decoded = tuple[int, tuple[float, ...] | None, str | None]


class TopicCodec:
    """Layout, fallback and validator of one hot topic.

    ``layout`` is the graph's own byte layout of the topic (``pack`` for publishing);
    ``wanted`` the slots of the layout that :meth:`decode` returns (a slice, or indices),
    checked finite under ``label`` (one label, or one name per value); ``msg_type``,
    ``problem`` and ``values_of`` the fallback for bytes of any other layout:
    deserialized, checked, and the same values read from the message.
    """

    def __init__(self, layout: FixedLayout, wanted: slice | Sequence[int],
                 label: str | Sequence[str], msg_type: Any,
                 problem: Callable[[Any], str | None],
                 values_of: Callable[[Any], tuple[float, ...]]) -> None:
        self.layout = layout
        self.wanted = wanted
        self.label = label
        self.msg_type = msg_type
        self.problem = problem
        self.values_of = values_of
        self.pack = layout.pack
        if isinstance(wanted, slice):
            self._pick: Callable[[tuple[float, ...]], tuple[float, ...]] = \
                operator.itemgetter(wanted)
        else:
            getter = operator.itemgetter(*wanted)
            self._pick = getter if len(wanted) > 1 else lambda v: (getter(v),)

    def decode(self, raw: bytes) -> Decoded:
        """``(stamp_ns, values, reason)`` of a serialized message; ``values`` is None and
        ``reason`` the one-line cause when the message must be rejected."""
        layout = self.layout
        if layout.matches(raw):
            values = self._pick(layout.unpack(raw))
            label = self.label
            if isinstance(label, str):
                reason = first_non_finite(values, label)
            else:
                reason = next((f"{name} is not finite ({v})" for name, v in
                               zip(label, values, strict=True) if not math.isfinite(v)), None)
            return stamp_ns(raw), None if reason else values, reason
        try:
            msg = deserialize_message(raw, self.msg_type)
        except Exception as exc:  # malformed bytes from a rogue writer
            return -1, None, f"cannot deserialize: {type(exc).__name__}"
        reason = self.problem(msg)
        return header_stamp_ns(msg), None if reason else self.values_of(msg), reason


def _positions_and_efforts(msg: JointState) -> tuple[float, ...]:
    return (*msg.position, *msg.effort) if len(msg.effort) else tuple(msg.position)


def joint_states_codec() -> TopicCodec:
    """``/joint_states``: position, velocity, effort per joint; decodes the positions and,
    when the sample has them, the efforts: ``q_1..3`` or ``q_1..3, effort_1..3``.

    The effort is the drive torque of the period that ended at the stamp, before the gear's
    losses (the simulator's, a CAN drive's 0x6077 "torque actual"): what the TDE takes as
    ``τ_{t-L}`` (docs/control.md). A sample without efforts is fine (positions only)."""
    n = N_JOINTS
    wanted = (*range(n), *range(2 * n, 3 * n))
    labels = (*(f"position[{i}]" for i in range(n)), *(f"effort[{i}]" for i in range(n)))
    return TopicCodec(joint_state_layout(JOINT_NAMES), wanted, labels, JointState,
                      lambda m: joint_state_problem(m, fields=("position",)),
                      _positions_and_efforts)


def effort_command_codec() -> TopicCodec:
    """``/effort_command``: efforts only; decodes the efforts."""
    return TopicCodec(joint_state_layout(JOINT_NAMES, position=False, velocity=False),
                      slice(0, N_JOINTS), "effort", JointState, effort_command_problem,
                      lambda m: tuple(m.effort))


def _point_values(msg: JointTrajectory) -> tuple[float, ...]:
    point = msg.points[0]
    return (*point.positions, *point.velocities, *point.accelerations)


def reference_codec() -> TopicCodec:
    """``/reference``: one point; decodes ``q_d + q̇_d + q̈_d``."""
    return TopicCodec(trajectory_point_layout(JOINT_NAMES), slice(0, 3 * N_JOINTS), "point",
                      JointTrajectory, trajectory_problem, _point_values)


def pose_layout() -> FixedLayout:
    """``/platform_pose`` and ``/reference_pose``: the plate position in the task frame."""
    return point_stamped_layout(frame_id="task")
