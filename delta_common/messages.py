"""Builders, readers and validators of the graph's standard messages. Uses ROS message types.

Messages (ARCHITECTURE.md, "Interfaces"): ``sensor_msgs/JointState`` (``/joint_states``,
``/effort_command``; names ``joint_1..3``), ``trajectory_msgs/JointTrajectory`` with one
point (``/reference``), ``geometry_msgs/PointStamped`` (poses), ``rosgraph_msgs/Clock``.
Stamps are integer nanoseconds converted only through :mod:`delta_common.timebase`.

Builders are *preallocated buffers*: one message object per publisher, created once with
its arrays at their final length, then filled in place each step and published. rclpy
converts a message to its C form inside ``publish``, so reusing the object right after is
safe. Measured (scripts/bench_transport.py, docs/executor.md): a new JointState with list
fields costs about 5 µs, filling a preallocated one in place about 1 µs.

Readers turn a received message into plain numbers (``stamp_ns``, numpy vectors) and the
validators return a one-line *reason for rejection* (or None) that a node counts in its
diagnostics instead of acting on a bad message:

    reason = joint_state_problem(msg)
    if reason: diagnostics.count("rejected"); log(reason); continue

:class:`CdrTemplate` writes and reads the CDR bytes of a fixed-layout JointState directly
(for raw publishers/subscriptions); see docs/executor.md for whether it pays off.
"""

from __future__ import annotations

import array
import math
import struct
from collections.abc import Sequence
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from delta_common.timebase import join_stamp, split_stamp

JOINT_NAMES: tuple[str, ...] = ("joint_1", "joint_2", "joint_3")
N_JOINTS = len(JOINT_NAMES)


class MessageError(ValueError):
    """A message cannot be built or read as asked (wrong length, bad stamp)."""


# -- stamps --------------------------------------------------------------------------------
def set_stamp(stamp: Time, stamp_ns: int) -> None:
    """Write integer nanoseconds into a ``builtin_interfaces/Time`` in place."""
    if stamp_ns < 0:
        raise MessageError(f"negative stamp {stamp_ns} ns")
    stamp.sec, stamp.nanosec = split_stamp(stamp_ns)


def stamp_ns(stamp: Time) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time``."""
    return join_stamp(stamp.sec, stamp.nanosec)


def header_stamp_ns(msg: Any) -> int:
    """Integer nanoseconds of ``msg.header.stamp``."""
    stamp = msg.header.stamp
    return join_stamp(stamp.sec, stamp.nanosec)


def copy_stamp(dst: Time, src: Time) -> None:
    """Copy a stamp field by field (no object sharing between messages)."""
    dst.sec = src.sec
    dst.nanosec = src.nanosec


# -- vectors -------------------------------------------------------------------------------
def as_vector(field: Any) -> np.ndarray:
    """A float64 numpy copy of a message array field (``array.array('d')`` or list)."""
    if isinstance(field, array.array):
        return np.frombuffer(field, dtype=np.float64).copy()
    return np.asarray(field, dtype=np.float64).copy()


def _fill(target: array.array, values: Any, label: str) -> None:
    if len(values) != len(target):
        raise MessageError(f"{label} needs {len(target)} values, got {len(values)}")
    if isinstance(values, np.ndarray):
        target[:] = array.array("d", np.ascontiguousarray(values, dtype=np.float64).tobytes())
    else:
        for i, value in enumerate(values):
            target[i] = value


class JointStateBuffer:
    """A preallocated ``sensor_msgs/JointState`` (names fixed, arrays at their length).

    ``position``/``velocity``/``effort`` flags choose which arrays are present (an effort
    command has only ``effort``). Fill in place, then ``pub.publish(buffer.msg)``.
    """

    def __init__(
        self,
        names: Sequence[str] = JOINT_NAMES,
        *,
        position: bool = True,
        velocity: bool = True,
        effort: bool = True,
        frame_id: str = "",
    ) -> None:
        n = len(names)
        msg = JointState()
        msg.header.frame_id = frame_id
        msg.name = list(names)
        zeros = array.array("d", bytes(8 * n))
        msg.position = array.array("d", zeros) if position else array.array("d")
        msg.velocity = array.array("d", zeros) if velocity else array.array("d")
        msg.effort = array.array("d", zeros) if effort else array.array("d")
        self.msg = msg
        self.n = n
        self._stamp = msg.header.stamp

    def set_stamp_ns(self, stamp_ns_value: int) -> None:
        """Header stamp = ``stamp_ns_value`` (time of the sample / of the state answered)."""
        self._stamp.sec, self._stamp.nanosec = split_stamp(stamp_ns_value)

    def copy_stamp_from(self, other: Any) -> None:
        """Header stamp = ``other.header.stamp`` (a command answers the state's stamp)."""
        src = other.header.stamp
        self._stamp.sec = src.sec
        self._stamp.nanosec = src.nanosec

    def set_position(self, *values: float) -> None:
        """Positions (rad), one float per joint."""
        _fill(self.msg.position, values, "position")

    def set_velocity(self, *values: float) -> None:
        """Velocities (rad/s), one float per joint."""
        _fill(self.msg.velocity, values, "velocity")

    def set_effort(self, *values: float) -> None:
        """Efforts (N·m), one float per joint."""
        _fill(self.msg.effort, values, "effort")

    def set_position_from(self, values: Any) -> None:
        """Positions from a sequence or numpy vector."""
        _fill(self.msg.position, values, "position")

    def set_velocity_from(self, values: Any) -> None:
        """Velocities from a sequence or numpy vector."""
        _fill(self.msg.velocity, values, "velocity")

    def set_effort_from(self, values: Any) -> None:
        """Efforts from a sequence or numpy vector."""
        _fill(self.msg.effort, values, "effort")


class TrajectoryPointBuffer:
    """A preallocated ``trajectory_msgs/JointTrajectory`` holding exactly one point.

    ``header.stamp`` is the time the point is for; ``time_from_start`` stays zero.
    """

    def __init__(self, names: Sequence[str] = JOINT_NAMES, frame_id: str = "") -> None:
        n = len(names)
        msg = JointTrajectory()
        msg.header.frame_id = frame_id
        msg.joint_names = list(names)
        point = JointTrajectoryPoint()
        zeros = array.array("d", bytes(8 * n))
        point.positions = array.array("d", zeros)
        point.velocities = array.array("d", zeros)
        point.accelerations = array.array("d", zeros)
        msg.points = [point]
        self.msg = msg
        self.point = point
        self.n = n

    def set_stamp_ns(self, stamp_ns_value: int) -> None:
        """Header stamp = the time the point is for."""
        set_stamp(self.msg.header.stamp, stamp_ns_value)

    def set_point(self, positions: Any, velocities: Any, accelerations: Any) -> None:
        """q_d, q̇_d, q̈_d of the point (sequences or numpy vectors of length n)."""
        _fill(self.point.positions, positions, "positions")
        _fill(self.point.velocities, velocities, "velocities")
        _fill(self.point.accelerations, accelerations, "accelerations")


class PointStampedBuffer:
    """A preallocated ``geometry_msgs/PointStamped`` (plate position, metres)."""

    def __init__(self, frame_id: str = "base") -> None:
        self.msg = PointStamped()
        self.msg.header.frame_id = frame_id

    def set(self, stamp_ns_value: int, x: float, y: float, z: float) -> None:
        """Stamp and coordinates."""
        set_stamp(self.msg.header.stamp, stamp_ns_value)
        point = self.msg.point
        point.x = float(x)
        point.y = float(y)
        point.z = float(z)


class ClockBuffer:
    """A preallocated ``rosgraph_msgs/Clock`` (lockstep ``/clock``)."""

    def __init__(self) -> None:
        self.msg = Clock()

    def set_stamp_ns(self, stamp_ns_value: int) -> None:
        """Clock = ``stamp_ns_value``."""
        set_stamp(self.msg.clock, stamp_ns_value)


def read_joint_state(msg: JointState) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """``(stamp_ns, position, velocity, effort)``, numpy copies (empty where absent)."""
    return (
        header_stamp_ns(msg),
        as_vector(msg.position),
        as_vector(msg.velocity),
        as_vector(msg.effort),
    )


def read_trajectory_point(
    msg: JointTrajectory,
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """``(stamp_ns, q_d, q̇_d, q̈_d)`` of a one-point trajectory (validate it first)."""
    point = msg.points[0]
    return (
        header_stamp_ns(msg),
        as_vector(point.positions),
        as_vector(point.velocities),
        as_vector(point.accelerations),
    )


def read_point(msg: PointStamped) -> tuple[int, np.ndarray]:
    """``(stamp_ns, [x, y, z])``."""
    p = msg.point
    return header_stamp_ns(msg), np.array((p.x, p.y, p.z))


# -- validators: a one-line reason for rejection, or None ---------------------------------
def vector_problem(values: Any, label: str, n: int = N_JOINTS) -> str | None:
    """Why ``values`` is not ``n`` finite floats (None if it is)."""
    if len(values) != n:
        return f"{label} has {len(values)} values, expected {n}"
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


def stamp_problem(got_ns: int, expected_ns: int) -> str | None:
    """Why a stamp is not the one expected (lockstep pairing), or None."""
    if got_ns != expected_ns:
        return f"stamp {got_ns} ns, expected {expected_ns} ns"
    return None


# -- lockstep pairing ------------------------------------------------------------------------
class StampPairer:
    """Pairs two streams by stamp: the controller's state k with its reference k.

    ``add_state``/``add_reference`` store an item under its stamp; :meth:`pop` returns
    ``(stamp, state, reference)`` for the oldest stamp present on both sides, and drops the
    unmatched items older than it (``dropped``). A stamp already answered, or a second item
    of a stamp already waiting on that side, is refused (``stale``/``duplicates``): no step
    is answered twice. At most ``capacity`` items wait on each side (oldest dropped).
    """

    def __init__(self, capacity: int = 64) -> None:
        if capacity < 1:
            raise MessageError(f"pairer capacity must be positive: {capacity}")
        self.capacity = capacity
        self._states: dict[int, Any] = {}
        self._references: dict[int, Any] = {}
        self.last_paired_ns: int | None = None
        self.dropped = 0
        self.stale = 0
        self.duplicates = 0

    def _add(self, side: dict[int, Any], stamp: int, item: Any) -> bool:
        if self.last_paired_ns is not None and stamp <= self.last_paired_ns:
            self.stale += 1
            return False
        if stamp in side:
            self.duplicates += 1
            return False
        side[stamp] = item
        if len(side) > self.capacity:
            del side[min(side)]
            self.dropped += 1
        return True

    def add_state(self, stamp: int, item: Any) -> bool:
        """Store a state; False (and counted) if stale or a duplicate."""
        return self._add(self._states, stamp, item)

    def add_reference(self, stamp: int, item: Any) -> bool:
        """Store a reference; False (and counted) if stale or a duplicate."""
        return self._add(self._references, stamp, item)

    def pop(self) -> tuple[int, Any, Any] | None:
        """The oldest complete pair, or None if no stamp is on both sides yet."""
        states, references = self._states, self._references
        if not states or not references:
            return None
        if len(states) <= len(references):
            common = [s for s in states if s in references]
        else:
            common = [s for s in references if s in states]
        if not common:
            return None
        stamp = min(common)
        state = states.pop(stamp)
        reference = references.pop(stamp)
        for side in (states, references):
            older = [s for s in side if s < stamp]
            for s in older:
                del side[s]
            self.dropped += len(older)
        self.last_paired_ns = stamp
        return stamp, state, reference

    @property
    def waiting(self) -> tuple[int, int]:
        """How many states and references wait for their partner."""
        return len(self._states), len(self._references)


# -- CDR in place ---------------------------------------------------------------------------
_ENCAPSULATION_CDR_LE = b"\x00\x01\x00\x00"
_STAMP = struct.Struct("<iI")


class _CdrWriter:
    """Minimal little-endian CDR (XCDR1) writer; alignment relative to the body start."""

    def __init__(self) -> None:
        self.body = bytearray()
        self.padding: list[tuple[int, int]] = []  # (start, end) in the full buffer

    def align(self, n: int) -> None:
        pad = -len(self.body) % n
        if pad:
            start = len(_ENCAPSULATION_CDR_LE) + len(self.body)
            self.padding.append((start, start + pad))
            self.body.extend(bytes(pad))

    def u32(self, value: int) -> None:
        self.align(4)
        self.body.extend(struct.pack("<I", value))

    def i32(self, value: int) -> None:
        self.align(4)
        self.body.extend(struct.pack("<i", value))

    def string(self, text: str) -> None:
        data = text.encode("utf-8") + b"\x00"
        self.u32(len(data))
        self.body.extend(data)

    def doubles(self, values: Sequence[float]) -> int:
        """Write a float64 sequence; the offset (in the full buffer) of its first value."""
        self.u32(len(values))
        if values:
            self.align(8)
        offset = len(_ENCAPSULATION_CDR_LE) + len(self.body)
        self.body.extend(struct.pack(f"<{len(values)}d", *values))
        return offset


class CdrTemplate:
    """CDR bytes of a ``JointState`` with a fixed layout, patched and read in place.

    The layout (names, array lengths) is fixed at construction; stamp and float values
    are written with ``struct.pack_into`` and read with ``struct.unpack_from``. Use with
    ``publisher.publish(template.to_bytes())`` and ``raw=True`` subscriptions. A received
    buffer of another layout is detected by :meth:`matches` (fall back to
    ``rclpy.serialization.deserialize_message``).
    """

    def __init__(
        self,
        names: Sequence[str],
        vectors: dict[str, int],
        frame_id: str = "",
    ) -> None:
        writer = _CdrWriter()
        writer.i32(0)
        writer.u32(0)
        writer.string(frame_id)
        writer.u32(len(names))
        for name in names:
            writer.string(name)
        self._offsets: dict[str, tuple[int, struct.Struct]] = {}
        for label in ("position", "velocity", "effort"):
            count = vectors.get(label, 0)
            offset = writer.doubles([0.0] * count)
            self._offsets[label] = (offset, struct.Struct(f"<{count}d"))
        self.buffer = bytearray(_ENCAPSULATION_CDR_LE + bytes(writer.body))
        self._fixed = self._fixed_segments(writer.padding)

    @classmethod
    def for_joint_state(
        cls,
        names: Sequence[str] = JOINT_NAMES,
        *,
        position: bool = True,
        velocity: bool = True,
        effort: bool = True,
        frame_id: str = "",
    ) -> CdrTemplate:
        """The template of a JointState with the given arrays (each one value per name)."""
        n = len(names)
        vectors = {"position": n if position else 0, "velocity": n if velocity else 0,
                   "effort": n if effort else 0}
        return cls(names, vectors, frame_id)

    def _fixed_segments(self, padding: list[tuple[int, int]]) -> list[tuple[int, int]]:
        """Byte ranges that must equal the template's: all but stamp, values, padding."""
        variable = [(4, 12), *padding] + [
            (offset, offset + fmt.size) for offset, fmt in self._offsets.values() if fmt.size
        ]
        variable.sort()
        segments, start = [], 0
        for lo, hi in variable:
            if lo > start:
                segments.append((start, lo))
            start = hi
        if start < len(self.buffer):
            segments.append((start, len(self.buffer)))
        return segments

    def __len__(self) -> int:
        return len(self.buffer)

    def matches(self, raw: bytes) -> bool:
        """True if ``raw`` has this template's layout (same names, array lengths)."""
        if len(raw) < len(self.buffer):
            return False
        buf = self.buffer
        return all(raw[lo:hi] == buf[lo:hi] for lo, hi in self._fixed)

    def set_stamp_ns(self, stamp_ns_value: int) -> None:
        """Header stamp."""
        _STAMP.pack_into(self.buffer, 4, *split_stamp(stamp_ns_value))

    def copy_stamp_from(self, raw: bytes) -> None:
        """Header stamp copied from another JointState's CDR bytes."""
        self.buffer[4:12] = raw[4:12]

    def stamp_ns(self, raw: bytes) -> int:
        """Header stamp of a JointState's CDR bytes (any layout: the stamp comes first)."""
        sec, nanosec = _STAMP.unpack_from(raw, 4)
        return join_stamp(sec, nanosec)

    def set_vector(self, label: str, *values: float) -> None:
        """``position``/``velocity``/``effort`` values."""
        offset, fmt = self._offsets[label]
        fmt.pack_into(self.buffer, offset, *values)

    def read_vector(self, raw: bytes, label: str) -> tuple[float, ...]:
        """``position``/``velocity``/``effort`` values of ``raw`` (check :meth:`matches`)."""
        offset, fmt = self._offsets[label]
        return fmt.unpack_from(raw, offset)

    def to_bytes(self) -> bytes:
        """The current bytes (a copy, safe to publish)."""
        return bytes(self.buffer)
