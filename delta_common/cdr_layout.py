"""Serialized (CDR) messages of a fixed layout, written and read in place. Uses rclpy.

The 1 kHz topics always carry the same layout (same joint names, same array lengths), so
their CDR bytes differ only in the header stamp and the float64 values. A
:class:`FixedLayout` is built once from a sample message whose float slots hold sentinel
values; it finds the byte offset of every slot, and then

* :meth:`FixedLayout.pack` writes a stamp and the values into a preallocated buffer that a
  publisher sends as is (``publisher.publish(bytes)``: no rclpy message conversion, no
  serialization);
* :meth:`FixedLayout.unpack` reads them back from a raw subscription's bytes after
  :meth:`FixedLayout.matches` has checked that everything else (names, lengths, frame id)
  is byte for byte the expected layout. Bytes of any other layout (a rogue publisher, a
  hardware bridge without velocities) fall back to ``deserialize_message`` and the full
  validators of :mod:`delta_common.messages`.

Measured in scripts/bench_transport.py: ``deserialize_message`` of a one-point
JointTrajectory about 12-25 µs, ``publish(msg)`` about 5 µs; ``unpack`` and ``pack`` about
1-2 µs each, ``publish(bytes)`` about 1.5 µs.
"""

from __future__ import annotations

import contextlib
import os
import struct
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from rclpy.serialization import deserialize_message, serialize_message

from delta_common.timebase import join_stamp, split_stamp

_STAMP = struct.Struct("<iI")
_STAMP_SPAN = (4, 12)  # after the 4-byte encapsulation header: first field is the stamp


class LayoutError(ValueError):
    """A sample message whose float slots cannot be located unambiguously."""


def _sentinel(i: int) -> float:
    # Subnormal-range values no real message field will hold by accident.
    return (i + 1) * 1.2345678901234567e-300


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """Silence the C library's messages about the malformed buffers probed below."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def _clean_cdr(raw: bytes, msg_type: Any) -> tuple[bytes, list[int]]:
    """``raw`` cut to its CDR length, with zeroed alignment padding.

    ``serialize_message`` returns the rmw buffer, which here holds bytes past the end of the
    CDR stream and uninitialised padding; strict readers (rosbags) reject the former and the
    latter would make other writers' bytes of the same layout fail :meth:`FixedLayout.matches`.
    A byte is padding when changing it leaves the deserialized message equal.
    """
    reference = deserialize_message(raw, msg_type)

    def same(candidate: bytes) -> bool:
        try:
            return deserialize_message(candidate, msg_type) == reference
        except Exception:  # too short, or a length field changed
            return False

    padding: list[int] = []
    with _quiet_stderr():
        end = len(raw)
        while end > 4 and same(raw[:end - 1]):
            end -= 1
        clean = bytearray(raw[:end])
        for i in range(4, end):
            flipped = bytearray(clean)
            flipped[i] ^= 0xFF
            if same(bytes(flipped)):
                clean[i] = 0
                padding.append(i)
    return bytes(clean), padding


class FixedLayout:
    """One message type with a fixed layout: ``n`` float64 slots and (optionally) a stamp."""

    def __init__(self, build_sample: Callable[[Sequence[float]], Any], n_slots: int, *,
                 stamped: bool = True) -> None:
        """``build_sample(values)`` returns a message with ``values`` in its float slots, in
        slot order; ``stamped``: the message starts with a ``builtin_interfaces/Time``."""
        sentinels = [_sentinel(i) for i in range(n_slots)]
        sample = build_sample(sentinels)
        raw, padding = _clean_cdr(serialize_message(sample), type(sample))
        offsets = []
        for value in sentinels:
            packed = struct.pack("<d", value)
            at = raw.find(packed)
            if at < 0 or raw.find(packed, at + 1) >= 0:
                raise LayoutError(f"float slot {value!r} not found exactly once")
            offsets.append(at)
        if offsets != sorted(offsets):
            raise LayoutError("float slots are not in increasing byte order")
        self.n_slots = n_slots
        self.stamped = stamped
        self.size = len(raw)
        self.buffer = bytearray(raw)
        first = offsets[0]
        fmt, pos = ["<"], first
        for off in offsets:
            if off > pos:
                fmt.append(f"{off - pos}x")
            fmt.append("d")
            pos = off + 8
        self._first = first
        self._values = struct.Struct("".join(fmt))  # reads skip the bytes between slots
        # Writes go run by run: a pad byte of the read format would overwrite the sequence
        # lengths that lie between two arrays.
        self._runs: list[tuple[int, struct.Struct, int, int]] = []
        i = 0
        while i < n_slots:
            j = i
            while j + 1 < n_slots and offsets[j + 1] == offsets[j] + 8:
                j += 1
            self._runs.append((offsets[i], struct.Struct(f"<{j - i + 1}d"), i, j + 1))
            i = j + 1
        variable = [(off, off + 8) for off in offsets] + [(i, i + 1) for i in padding]
        if stamped:
            variable.append(_STAMP_SPAN)
        variable.sort()
        segments, start = [], 0
        for lo, hi in variable:
            if lo > start:
                segments.append((start, lo))
            start = hi
        if start < self.size:
            segments.append((start, self.size))
        self._fixed = [(lo, hi, bytes(raw[lo:hi])) for lo, hi in segments]

    def matches(self, raw: bytes) -> bool:
        """Whether ``raw`` has this layout: every byte but stamp, values and alignment padding
        equal; every length field lies in that prefix, so another layout cannot match."""
        if len(raw) < self.size:  # writers may append alignment bytes past the CDR end
            return False
        view = memoryview(raw)
        return all(view[lo:hi] == ref for lo, hi, ref in self._fixed)

    def unpack(self, raw: bytes) -> tuple[float, ...]:
        """The ``n`` float values of ``raw`` (check :meth:`matches` first)."""
        return self._values.unpack_from(raw, self._first)

    def stamp_ns(self, raw: bytes) -> int:
        """The stamp of ``raw`` (any stamped message: the stamp comes first)."""
        return join_stamp(*_STAMP.unpack_from(raw, 4))

    def pack(self, values: Sequence[float], stamp_ns: int | None = None) -> bytes:
        """Bytes with these values (and stamp), ready for ``publisher.publish``."""
        if stamp_ns is not None:
            _STAMP.pack_into(self.buffer, 4, *split_stamp(stamp_ns))
        self._write(values)
        return bytes(self.buffer)

    def _write(self, values: Sequence[float]) -> None:
        if len(values) != self.n_slots:
            raise LayoutError(f"{len(values)} values for {self.n_slots} slots")
        buffer = self.buffer
        for offset, run, lo, hi in self._runs:
            run.pack_into(buffer, offset, *values[lo:hi])

    def pack_with_stamp_of(self, values: Sequence[float], raw: bytes) -> bytes:
        """Bytes with these values and the stamp copied from another message's bytes."""
        self.buffer[4:12] = raw[4:12]
        self._write(values)
        return bytes(self.buffer)


# -- the graph's layouts ----------------------------------------------------------------------
def joint_state_layout(names: Sequence[str], *, position: bool = True, velocity: bool = True,
                       effort: bool = True, frame_id: str = "") -> FixedLayout:
    """``sensor_msgs/JointState``: slots = position, velocity, effort (those present)."""
    from sensor_msgs.msg import JointState

    n = len(names)
    present = [position, velocity, effort]

    def build(values: Sequence[float]) -> JointState:
        msg = JointState()
        msg.header.frame_id = frame_id
        msg.name = list(names)
        chunks, i = [], 0
        for flag in present:
            chunks.append(list(values[i:i + n]) if flag else [])
            i += n if flag else 0
        msg.position, msg.velocity, msg.effort = chunks
        return msg

    return FixedLayout(build, n * sum(present))


def trajectory_point_layout(names: Sequence[str], frame_id: str = "") -> FixedLayout:
    """``trajectory_msgs/JointTrajectory`` with one point: slots = q, q̇, q̈."""
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    n = len(names)

    def build(values: Sequence[float]) -> JointTrajectory:
        msg = JointTrajectory()
        msg.header.frame_id = frame_id
        msg.joint_names = list(names)
        point = JointTrajectoryPoint()
        point.positions = list(values[:n])
        point.velocities = list(values[n:2 * n])
        point.accelerations = list(values[2 * n:])
        msg.points = [point]
        return msg

    return FixedLayout(build, 3 * n)


def point_stamped_layout(frame_id: str = "") -> FixedLayout:
    """``geometry_msgs/PointStamped``: slots = x, y, z."""
    from geometry_msgs.msg import PointStamped

    def build(values: Sequence[float]) -> PointStamped:
        msg = PointStamped()
        msg.header.frame_id = frame_id
        msg.point.x, msg.point.y, msg.point.z = values
        return msg

    return FixedLayout(build, 3)


class StampOnlyLayout:
    """A message that is only a stamp (``rosgraph_msgs/Clock``)."""

    def __init__(self, raw: bytes) -> None:
        self.buffer = bytearray(raw)
        self.size = len(raw)

    def pack(self, stamp_ns: int) -> bytes:
        """Bytes of the message holding ``stamp_ns``."""
        _STAMP.pack_into(self.buffer, 4, *split_stamp(stamp_ns))
        return bytes(self.buffer)


def clock_layout() -> StampOnlyLayout:
    """``rosgraph_msgs/Clock``: the stamp only."""
    from rosgraph_msgs.msg import Clock

    return StampOnlyLayout(_clean_cdr(serialize_message(Clock()), Clock)[0])


def float_array_layout(labels: Sequence[str]) -> FixedLayout:
    """``std_msgs/Float64MultiArray`` of ``len(labels)`` values, one dimension labelled with
    the comma-joined ``labels`` (no stamp: by convention the first value carries it)."""
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    n = len(labels)

    def build(values: Sequence[float]) -> Float64MultiArray:
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label=",".join(labels), size=n, stride=n)]
        msg.data = list(values)
        return msg

    return FixedLayout(build, n, stamped=False)
