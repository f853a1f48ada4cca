"""rclpy side of the bag tools: message classes by name, QoS to and from bag metadata.

Used by the recorder and replay nodes only (this module imports rclpy); the bag formats
themselves are handled by ROS-free modules.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Any

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

from delta_bag.errors import BagError

#: rclpy's "infinite" duration, written by rosbag2 as sec=9223372036, nsec=854775807.
_INFINITE_NS = 2**63 - 1


def message_class(msgtype: str) -> Any:
    """The rclpy message class of ``pkg/msg/Type``; :class:`BagError` if not importable."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg" or not all(parts):
        raise BagError(f"'{msgtype}' is not a message type name of the form pkg/msg/Type")
    try:
        module = importlib.import_module(f"{parts[0]}.msg")
        return getattr(module, parts[2])
    except (ImportError, AttributeError):
        raise BagError(f"message type {msgtype} is not installed for rclpy") from None


def _duration_to_bag(duration: Duration) -> QosTime:
    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    return QosTime(sec, nsec)


def _enum_by_name(enum: Any, name: str, default: Any) -> Any:
    return enum[name] if name in enum.__members__ else default


def qos_to_bag(profile: QoSProfile) -> Qos:
    """rclpy QoS profile -> rosbags :class:`Qos` (the ``offered_qos_profiles`` entries)."""
    return Qos(
        history=_enum_by_name(QosHistory, profile.history.name, QosHistory.UNKNOWN),
        depth=int(profile.depth),
        reliability=_enum_by_name(QosReliability, profile.reliability.name, QosReliability.UNKNOWN),
        durability=_enum_by_name(QosDurability, profile.durability.name, QosDurability.UNKNOWN),
        deadline=_duration_to_bag(profile.deadline),
        lifespan=_duration_to_bag(profile.lifespan),
        liveliness=_enum_by_name(QosLiveliness, profile.liveliness.name, QosLiveliness.UNKNOWN),
        liveliness_lease_duration=_duration_to_bag(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def _bag_duration(time: QosTime) -> Duration:
    ns = int(time.sec) * 1_000_000_000 + int(time.nsec)
    return Duration(nanoseconds=0 if ns >= _INFINITE_NS else ns)


def qos_from_bag(profiles: Sequence[Qos], default_depth: int = 10) -> QoSProfile:
    """Publisher QoS for replaying a topic recorded with ``profiles`` (like ros2 bag play:
    the first recorded publisher's reliability, durability and history)."""
    profile = QoSProfile(depth=default_depth)
    if not profiles:
        return profile
    first = profiles[0]
    if first.reliability in (QosReliability.RELIABLE, QosReliability.BEST_EFFORT):
        profile.reliability = ReliabilityPolicy[first.reliability.name]
    if first.durability in (QosDurability.VOLATILE, QosDurability.TRANSIENT_LOCAL):
        profile.durability = DurabilityPolicy[first.durability.name]
    if first.history == QosHistory.KEEP_ALL:
        profile.history = HistoryPolicy.KEEP_ALL
    elif first.depth > 0:
        profile.depth = max(int(first.depth), default_depth)
    if first.liveliness == QosLiveliness.MANUAL_BY_TOPIC:
        profile.liveliness = LivelinessPolicy.MANUAL_BY_TOPIC
    profile.deadline = _bag_duration(first.deadline)
    profile.lifespan = _bag_duration(first.lifespan)
    return profile


def subscription_qos(offered: Sequence[QoSProfile], depth: int, *,
                     latched: bool = False) -> QoSProfile:
    """Subscription QoS that matches every publisher in ``offered`` (like ros2 bag record):
    reliable unless one publisher is best effort, transient local only if all are.

    ``latched`` (a topic published once, like ``/robot_description``): transient local also
    while no publisher is known yet, so that a publisher discovered later, which published
    before this reader matched it, still delivers its sample.
    """
    profile = QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST)
    profile.reliability = ReliabilityPolicy.RELIABLE
    profile.durability = DurabilityPolicy.VOLATILE
    if any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in offered):
        profile.reliability = ReliabilityPolicy.BEST_EFFORT
    if (offered or latched) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                    for p in offered):
        profile.durability = DurabilityPolicy.TRANSIENT_LOCAL
    return profile
