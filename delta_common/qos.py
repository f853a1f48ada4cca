"""QoS profiles and topic names of the node graph (ARCHITECTURE.md, "Interfaces"). Uses rclpy.

* data topics (``/joint_states``, ``/reference``, ``/effort_command``, ``/controller/state``,
  ``/platform_pose``, ``/reference_pose``): reliable, keep last ``depth`` (100 by default,
  the ``qos_depth`` parameter of every node), volatile. Reliable is what makes lockstep
  lossless; keep-last bounds memory when a reader stalls.
* ``/diagnostics``, ``/clock``, ``/robot_markers`` and ``/tracking_error``: the ROS 2 default
  profile (reliable, keep last 10).
* ``/robot_description``: reliable, keep last 1, transient local (as ``robot_state_publisher``
  offers it): a reader that comes later still gets the URDF.
  rclpy's own ``/clock`` reader (``use_sim_time``) is best effort, keep last 1, which is
  compatible with a reliable writer.

Usage::

    from delta_common import qos
    pub = node.create_publisher(JointState, qos.JOINT_STATES, qos.data_qos(depth))
"""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

from delta_common.ros_params import ParamSpec
from delta_common.topic_names import (  # re-exported: qos.JOINT_STATES etc.
    CLOCK,
    CONTROLLER_STATE,
    DIAGNOSTICS,
    EFFORT_COMMAND,
    JOINT_STATES,
    PLATFORM_POSE,
    REFERENCE,
    REFERENCE_POSE,
    ROBOT_DESCRIPTION,
    ROBOT_MARKERS,
    TRACKING_ERROR,
)

#: Keep last 100 (100 ms at 1 kHz): ARCHITECTURE.md's "keep last 10 (configurable)" raised so
#: that a reader that lags by a few milliseconds (the recorder writing a chunk, a test
#: listener) loses nothing: a reliable keep-last writer drops what its history overwrites.
DEFAULT_DATA_DEPTH = 100


#: The data topics (reliable, keep last ``depth``), as in ARCHITECTURE.md.
DATA_TOPICS = (
    JOINT_STATES,
    REFERENCE,
    EFFORT_COMMAND,
    CONTROLLER_STATE,
    PLATFORM_POSE,
    REFERENCE_POSE,
)

#: The ``qos_depth`` parameter every node declares (one row of its parameter table).
QOS_DEPTH_PARAM = ParamSpec(
    "qos_depth",
    DEFAULT_DATA_DEPTH,
    "history depth (keep last N) of the reliable data topics",
    range=(1, 1000),
    read_only=True,
)


class QoSError(ValueError):
    """A QoS setting outside what the graph supports."""


def data_qos(depth: int = DEFAULT_DATA_DEPTH) -> QoSProfile:
    """Reliable, keep last ``depth``, volatile: the profile of every data topic."""
    if not isinstance(depth, int) or isinstance(depth, bool) or depth < 1:
        raise QoSError(f"QoS depth must be a positive integer: {depth!r}")
    return _reliable_keep_last(depth, DurabilityPolicy.VOLATILE)


def _reliable_keep_last(depth: int, durability: DurabilityPolicy) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=durability)


def default_qos() -> QoSProfile:
    """The ROS 2 default profile (reliable, keep last 10, volatile)."""
    return _reliable_keep_last(10, DurabilityPolicy.VOLATILE)


def diagnostics_qos() -> QoSProfile:
    """``/diagnostics``: the default profile."""
    return default_qos()


def clock_qos() -> QoSProfile:
    """``/clock`` (lockstep): the default profile."""
    return default_qos()


def latched_qos() -> QoSProfile:
    """``/robot_description``: reliable, keep last 1, transient local (late readers get it)."""
    return _reliable_keep_last(1, DurabilityPolicy.TRANSIENT_LOCAL)


#: Topics published once and kept for late readers (transient local).
LATCHED_TOPICS = (ROBOT_DESCRIPTION,)


def topic_qos(topic: str, depth: int = DEFAULT_DATA_DEPTH) -> QoSProfile:
    """The profile of ``topic`` (one of the names above); :class:`QoSError` otherwise."""
    if topic in DATA_TOPICS:
        return data_qos(depth)
    if topic in (DIAGNOSTICS, CLOCK, ROBOT_MARKERS, TRACKING_ERROR):
        return default_qos()
    if topic in LATCHED_TOPICS:
        return latched_qos()
    raise QoSError(f"no QoS profile defined for topic '{topic}'")
