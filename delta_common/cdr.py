"""The one CDR layer of the graph: byte layouts computed from the ``rosbags`` type
definitions, used by the nodes at 1 kHz and by the bag tools at NumPy speed. No rclpy import.

Every message of a topic of this graph has one byte layout (same joint names, same array
lengths), so its CDR bytes differ from message to message only in the header stamp and the
numbers. :func:`layout_of` walks one message with the Jazzy type definitions of
``rosbags`` and says where each field lies. On top of it:

* :class:`FixedLayout`, for the nodes' hot topics: the layout of a template message,
  with :meth:`~FixedLayout.pack` (stamp and float64 values written into a preallocated
  buffer that a publisher sends as is, ``publisher.publish(bytes)``: no message
  conversion, no serialization), :meth:`~FixedLayout.unpack` (the values read from a raw
  subscription's bytes) and :meth:`~FixedLayout.matches` (everything but stamp, values and
  alignment padding is byte for byte the template's; bytes of any other layout go to the
  fallback of :mod:`delta_common.codecs`). Measured in delta_bench/transport.py:
  ``deserialize_message`` of a one-point JointTrajectory about 12-25 µs,
  ``publish(msg)`` about 5 µs; ``unpack`` and ``pack`` about 1-2 µs each,
  ``publish(bytes)`` about 1.5 µs.
* :func:`decode_columns` / :func:`encode_columns`, for bags: a 60 s bag of the graph at
  1 kHz holds ~60 000 messages per topic; deserializing them one by one with ``rosbags``
  costs ~9 µs each. Messages whose every length prefix (strings, sequences) has the same
  value at the same offset share a layout, so :func:`decode_columns` groups the messages
  that way, checks the prefixes of all of them with a few vectorized comparisons, and cuts
  the numeric fields out of a ``(messages, bytes)`` array as columns. Messages of another
  layout start a group of their own; non-little-endian CDR falls back to ``rosbags``
  deserialization, message by message. The result is identical to ``rosbags`` (tested
  field by field).
* :func:`stamp_ns`: the header stamp of any stamped message (it comes first).

Field paths: ``header.stamp.sec``, ``position``, ``points[0].positions``, ``point.x``.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from rosbags.interfaces import Nodetype
from rosbags.typesys import Stores, get_typestore

from delta_common.timebase import join_stamp, split_stamp
from delta_common.topic_names import (
    CLOCK_TYPE,
    FLOAT64_ARRAY_TYPE,
    JOINT_STATE_TYPE,
    POINT_STAMPED_TYPE,
    TRAJECTORY_TYPE,
)

#: Encapsulation header of little-endian plain CDR (XCDR1), what rmw_fastrtps writes.
CDR_LE = b"\x00\x01"
_ENCAPSULATION_BYTES = 4
#: Bytes of padding a serializer may leave after the last field.
_MAX_TRAILING = 7

_SIZES: dict[str, int] = {
    "bool": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1,
    "int16": 2, "uint16": 2, "int32": 4, "uint32": 4,
    "int64": 8, "uint64": 8, "float32": 4, "float64": 8,
}
_DTYPES: dict[str, str] = {
    "bool": "?", "byte": "u1", "char": "u1", "int8": "i1", "uint8": "u1",
    "int16": "<i2", "uint16": "<u2", "int32": "<i4", "uint32": "<u4",
    "int64": "<i8", "uint64": "<u8", "float32": "<f4", "float64": "<f8",
}
_U32 = struct.Struct("<I")
#: ``builtin_interfaces/Time`` (sec int32, nanosec uint32), the first field of every stamped
#: message of the graph, right after the encapsulation header.
_STAMP = struct.Struct("<iI")
STAMP_SPAN = (_ENCAPSULATION_BYTES, _ENCAPSULATION_BYTES + _STAMP.size)


def jazzy_typestore() -> Any:
    """A fresh ``rosbags`` typestore of ROS 2 Jazzy's standard messages (a bag reader
    registers the bag's own definitions into it)."""
    return get_typestore(Stores.ROS2_JAZZY)


@functools.cache
def graph_typestore() -> Any:
    """The shared Jazzy typestore the graph's layouts are computed from (never modified)."""
    return jazzy_typestore()


def stamp_ns(raw: bytes | bytearray | memoryview) -> int:
    """The stamp (ns) of a serialized stamped message, read in place (the
    ``builtin_interfaces/Time`` comes first: ``header.stamp``, ``Clock.clock``)."""
    return join_stamp(*_STAMP.unpack_from(raw, _ENCAPSULATION_BYTES))


def peek_stamp_ns(raw: bytes | bytearray | memoryview) -> int | None:
    """:func:`stamp_ns` for bytes of unknown origin: None unless they start with the
    little-endian CDR header and hold a whole stamp (then only a full decode can tell).
    O(1): what a node reads first to reject a message by its stamp (issue 13)."""
    if len(raw) < STAMP_SPAN[1] or raw[0:2] != CDR_LE:
        return None
    sec, nanosec = _STAMP.unpack_from(raw, _ENCAPSULATION_BYTES)
    if nanosec >= 1_000_000_000:
        return None
    return join_stamp(sec, nanosec)


def write_stamp(buffer: bytearray, stamp_ns_value: int) -> None:
    """Write a stamp (ns) into a serialized stamped message in place."""
    _STAMP.pack_into(buffer, _ENCAPSULATION_BYTES, *split_stamp(stamp_ns_value))


class CdrError(ValueError):
    """A message does not decode as the type it is said to be (one-line message)."""


@dataclass(frozen=True)
class Layout:
    """Byte layout of one message: its length prefixes and where its fields are."""

    size: int
    prefixes: tuple[tuple[int, int], ...]
    #: path -> (offset, dtype, count); count is -1 for a scalar field.
    numeric: dict[str, tuple[int, str, int]] = field(default_factory=dict)
    #: path -> (offset of the characters, length without the NUL).
    strings: dict[str, tuple[int, int]] = field(default_factory=dict)
    #: Byte offsets of the alignment padding between fields.
    padding: tuple[int, ...] = ()


def _align(pos: int, size: int) -> int:
    rel = pos - _ENCAPSULATION_BYTES
    return _ENCAPSULATION_BYTES + (rel + size - 1) // size * size


class _Walker:
    def __init__(self, raw: bytes | memoryview, typestore: Any) -> None:
        self.raw = raw
        self.fielddefs = typestore.fielddefs
        self.prefixes: list[tuple[int, int]] = []
        self.numeric: dict[str, tuple[int, str, int]] = {}
        self.strings: dict[str, tuple[int, int]] = {}
        #: Byte spans that hold a field (the rest after the header is alignment padding).
        self.covered: list[tuple[int, int]] = []

    def _need(self, pos: int, size: int) -> None:
        if pos + size > len(self.raw):
            raise CdrError(f"message truncated: needs {pos + size} bytes, has {len(self.raw)}")

    def _u32(self, pos: int) -> int:
        self._need(pos, 4)
        return _U32.unpack_from(self.raw, pos)[0]

    def _string(self, pos: int, path: str) -> int:
        pos = _align(pos, 4)
        n = self._u32(pos)
        self.prefixes.append((pos, n))
        self.covered.append((pos, pos + 4 + n))
        if n < 1:
            raise CdrError(f"field {path}: string without terminating NUL")
        self._need(pos + 4, n)
        self.strings[path] = (pos + 4, n - 1)
        return pos + 4 + n

    def _base(self, typename: str, pos: int, path: str, count: int) -> int:
        if typename == "string":
            if count < 0:
                return self._string(pos, path)
            for i in range(count):
                pos = self._string(pos, f"{path}[{i}]")
            return pos
        size = _SIZES.get(typename)
        if size is None:
            raise CdrError(f"field {path}: type {typename} not supported by the column decoder")
        if count != 0:
            pos = _align(pos, size)
        n = 1 if count < 0 else count
        self._need(pos, n * size)
        self.numeric[path] = (pos, _DTYPES[typename], count)
        self.covered.append((pos, pos + n * size))
        return pos + n * size

    def walk(self, msgtype: str, pos: int, path: str) -> int:
        try:
            fields = self.fielddefs[msgtype][1]
        except KeyError:
            raise CdrError(f"unknown message type {msgtype}") from None
        for name, (nodetype, spec) in fields:
            here = path + name
            if nodetype == Nodetype.BASE:
                pos = self._base(spec[0], pos, here, -1)
            elif nodetype == Nodetype.NAME:
                pos = self.walk(spec, pos, here + ".")
            else:
                (subtype, subspec), length = spec
                if nodetype == Nodetype.SEQUENCE:
                    pos = _align(pos, 4)
                    length = self._u32(pos)
                    self.prefixes.append((pos, length))
                    self.covered.append((pos, pos + 4))
                    pos += 4
                    if length > len(self.raw):
                        raise CdrError(f"field {here}: sequence length {length} exceeds message")
                if subtype == Nodetype.BASE:
                    pos = self._base(subspec[0], pos, here, length)
                else:
                    for i in range(length):
                        pos = self.walk(subspec, pos, f"{here}[{i}].")
        return pos


def layout_of(raw: bytes | memoryview, msgtype: str, typestore: Any) -> Layout:
    """Layout of one little-endian CDR message of ``msgtype``; :class:`CdrError` if the
    bytes cannot be such a message."""
    if len(raw) < _ENCAPSULATION_BYTES or bytes(raw[:2]) != CDR_LE:
        raise CdrError("not a little-endian CDR message")
    walker = _Walker(raw, typestore)
    end = walker.walk(msgtype, _ENCAPSULATION_BYTES, "")
    if not 0 <= len(raw) - end <= _MAX_TRAILING:
        raise CdrError(f"{len(raw) - end} bytes left after the last field of {msgtype}")
    covered = np.zeros(end, dtype=bool)
    covered[:_ENCAPSULATION_BYTES] = True
    for lo, hi in walker.covered:
        covered[lo:hi] = True
    padding = tuple(int(i) for i in np.flatnonzero(~covered))
    return Layout(len(raw), tuple(walker.prefixes), walker.numeric, walker.strings, padding)


@dataclass
class Columns:
    """Decoded fields of ``n`` messages: ``numeric[path]`` has shape ``(n,)`` or
    ``(n, count)``; ``strings[path]`` is a list of ``n`` strings."""

    n: int
    numeric: dict[str, np.ndarray] = field(default_factory=dict)
    strings: dict[str, list[str]] = field(default_factory=dict)
    layouts: int = 0


@dataclass
class MessageBlock:
    """Many serialized messages in one byte buffer: message i is
    ``buffer[starts[i]:starts[i] + lengths[i]]`` (no per-message bytes objects)."""

    buffer: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray

    @classmethod
    def from_list(cls, raws: Sequence[bytes | memoryview]) -> MessageBlock:
        """Pack a list of messages."""
        lengths = np.fromiter((len(r) for r in raws), dtype=np.int64, count=len(raws))
        starts = np.zeros(len(raws), dtype=np.int64)
        if len(raws) > 1:
            np.cumsum(lengths[:-1], out=starts[1:])
        buffer = np.frombuffer(b"".join(bytes(r) for r in raws), dtype=np.uint8)
        return cls(buffer, starts, lengths)

    def __len__(self) -> int:
        return int(self.starts.size)

    def message(self, i: int) -> bytes:
        """Message ``i`` as bytes."""
        start = int(self.starts[i])
        return self.buffer[start:start + int(self.lengths[i])].tobytes()

    def messages(self) -> list[bytes]:
        """Every message as bytes."""
        return [self.message(i) for i in range(len(self))]

    def rows(self, index: np.ndarray, size: int) -> np.ndarray:
        """Messages ``index`` (all of length ``size``) as a ``(len(index), size)`` array."""
        return self.buffer[self.starts[index][:, None] + np.arange(size)]

    def encapsulation_ok(self) -> bool:
        """Every message starts with the little-endian CDR header."""
        if not len(self):
            return True
        if np.any(self.lengths < 4):
            return False
        return bool(np.all(self.buffer[self.starts] == CDR_LE[0])
                    and np.all(self.buffer[self.starts + 1] == CDR_LE[1]))


def as_block(messages: Sequence[bytes] | MessageBlock) -> MessageBlock:
    """``messages`` as a :class:`MessageBlock`."""
    return messages if isinstance(messages, MessageBlock) else MessageBlock.from_list(messages)


def _attr_path(msg: Any, path: str) -> Any:
    obj = msg
    for part in path.split("."):
        if part.endswith("]"):
            name, _, index = part[:-1].partition("[")
            obj = getattr(obj, name)[int(index)]
        else:
            obj = getattr(obj, part)
    return obj


def _decode_slow(
    raws: Sequence[bytes], msgtype: str, typestore: Any, numeric: Sequence[str],
    strings: Sequence[str],
) -> Columns:
    cols = Columns(len(raws), layouts=-1)
    values: dict[str, list[Any]] = {p: [] for p in numeric}
    texts: dict[str, list[str]] = {p: [] for p in strings}
    for i, raw in enumerate(raws):
        try:
            msg = typestore.deserialize_cdr(raw, msgtype)
            for p in numeric:
                values[p].append(np.asarray(_attr_path(msg, p)))
            for p in strings:
                texts[p].append(str(_attr_path(msg, p)))
        except (IndexError, AttributeError):
            raise CdrError(f"message {i} has no field {p}") from None
        except Exception as exc:  # rosbags raises assorted errors on garbage
            raise CdrError(f"message {i} does not decode as {msgtype}: {exc}") from None
    for p, vals in values.items():
        shapes = {v.shape for v in vals}
        if len(shapes) > 1:
            raise CdrError(f"field {p} changes length between messages")
        cols.numeric[p] = np.array(vals) if vals else np.zeros((0,))
    cols.strings = texts
    return cols


def decode_columns(
    messages: Sequence[bytes] | MessageBlock,
    msgtype: str,
    typestore: Any,
    numeric: Sequence[str] = (),
    strings: Sequence[str] = (),
) -> Columns:
    """Decode the fields ``numeric`` (arrays) and ``strings`` of every message.

    Raises :class:`CdrError` if a message is not a ``msgtype`` message, lacks a requested
    field, or a field changes length between messages.
    """
    block = as_block(messages)
    n = len(block)
    cols = Columns(n)
    if n == 0:
        cols.numeric = {p: np.zeros((0,)) for p in numeric}
        cols.strings = {p: [] for p in strings}
        return cols
    if not block.encapsulation_ok():
        return _decode_slow(block.messages(), msgtype, typestore, numeric, strings)
    out_numeric: dict[str, np.ndarray] = {}
    out_strings: dict[str, list[str]] = {p: [""] * n for p in strings}
    for _size, group, layout, rows, data in _layout_groups(block, msgtype, typestore):
        cols.layouts += 1
        index = group[rows]
        for path in numeric:
            if path not in layout.numeric:
                raise CdrError(f"message {int(index[0])} has no field {path}")
            off, dtype, count = layout.numeric[path]
            width = np.dtype(dtype).itemsize * (1 if count < 0 else count)
            chunk = np.ascontiguousarray(data[:, off:off + width]).view(dtype)
            values = chunk[:, 0] if count < 0 else chunk.reshape(len(rows), count)
            if path not in out_numeric:
                out_numeric[path] = np.zeros((n, *values.shape[1:]), dtype=values.dtype)
            elif out_numeric[path].shape[1:] != values.shape[1:]:
                raise CdrError(f"field {path} changes length between messages")
            out_numeric[path][index] = values
        for path in strings:
            if path not in layout.strings:
                raise CdrError(f"message {int(index[0])} has no field {path}")
            off, length = layout.strings[path]
            chars = data[:, off:off + length]
            target = out_strings[path]
            try:
                if np.all(chars == chars[0]):
                    text = chars[0].tobytes().decode()
                    for i in index:
                        target[i] = text
                else:
                    for i, row in zip(index, chars, strict=True):
                        target[i] = row.tobytes().decode()
            except UnicodeDecodeError:
                raise CdrError(f"field {path} is not valid UTF-8") from None
    for path in numeric:
        cols.numeric[path] = out_numeric[path]
    cols.strings = out_strings
    return cols


def _layout_groups(block: MessageBlock, msgtype: str, typestore: Any) -> Any:
    """Yield ``(size, group, layout, rows, data)``: the messages ``group[rows]`` (all of
    byte length ``size``, their bytes ``data``) share ``layout``."""
    for size in np.unique(block.lengths):
        group = np.flatnonzero(block.lengths == size)
        data_all = block.rows(group, int(size))
        pending = np.arange(group.size)
        while pending.size:
            template = int(group[pending[0]])
            try:
                layout = layout_of(block.message(template), msgtype, typestore)
            except CdrError as exc:
                raise CdrError(f"message {template}: {exc}") from None
            rows = pending
            if layout.prefixes:
                offsets = np.array([off for off, _ in layout.prefixes], dtype=np.int64)
                expected = np.array([val for _, val in layout.prefixes], dtype="<u4")
                gathered = data_all[rows[:, None, None], offsets[None, :, None] + np.arange(4)]
                found = np.ascontiguousarray(gathered).view("<u4")[..., 0]
                same = np.all(found == expected, axis=1)
                rows, pending = pending[same], pending[~same]
            else:
                pending = pending[:0]
            yield int(size), group, layout, rows, data_all[rows]


def check_messages(messages: Sequence[bytes] | MessageBlock, msgtype: str,
                   typestore: Any) -> int:
    """Check that every message decodes as ``msgtype`` (vectorized length-prefix check of
    all messages, plus a full ``rosbags`` deserialization of one message of each layout).
    Returns the number of distinct layouts; :class:`CdrError` on the first bad one."""
    block = as_block(messages)
    if not len(block):
        return 0
    if not block.encapsulation_ok():
        _decode_slow(block.messages(), msgtype, typestore, (), ())
        return -1
    layouts = 0
    for _size, group, _layout, rows, _data in _layout_groups(block, msgtype, typestore):
        index = int(group[rows[0]])
        try:
            typestore.deserialize_cdr(block.message(index), msgtype)
        except Exception as exc:
            raise CdrError(f"message {index} does not decode as {msgtype}: {exc}") from None
        layouts += 1
    return layouts


def encode_columns(msgtype: str, template: Any, columns: Mapping[str, np.ndarray], n: int,
                   typestore: Any | None = None) -> list[bytes]:
    """``n`` CDR messages equal to ``template`` (a ``rosbags`` message) except the numeric
    ``columns`` (path -> values of shape ``(n,)`` or ``(n, count)``; the template fixes every
    array length): the inverse of :func:`decode_columns`."""
    store = typestore if typestore is not None else graph_typestore()
    raw = bytes(store.serialize_cdr(template, msgtype))
    layout = layout_of(raw, msgtype, store)
    block = np.tile(np.frombuffer(raw, dtype=np.uint8), (n, 1))
    for path, values in columns.items():
        off, dtype, count = layout.numeric[path]
        width = max(count, 1)
        array = np.ascontiguousarray(np.asarray(values).astype(dtype).reshape(n, width))
        block[:, off:off + array.itemsize * width] = array.view(np.uint8).reshape(n, -1)
    return [row.tobytes() for row in block]


# -- fixed layouts of the hot topics -----------------------------------------------------------
class LayoutError(ValueError):
    """A template whose float slots are not float64 fields of its type."""


class FixedLayout:
    """One message type with a fixed layout: ``n_slots`` float64 slots and (optionally) a
    stamp, everything else as in the template.

    ``slots`` are field paths of float64 fields (scalars or arrays, a path per field, in
    the order their values are packed and unpacked); ``stamped``: the message starts with
    a ``builtin_interfaces/Time``.
    """

    def __init__(self, msgtype: str, template: Any, slots: Sequence[str], *,
                 stamped: bool = True, typestore: Any | None = None) -> None:
        store = typestore if typestore is not None else graph_typestore()
        raw = bytes(store.serialize_cdr(template, msgtype))
        layout = layout_of(raw, msgtype, store)
        offsets: list[int] = []
        for path in slots:
            off, dtype, count = layout.numeric.get(path, (0, "", 0))
            if dtype != "<f8":
                raise LayoutError(f"{msgtype}: {path} is not a float64 field")
            offsets.extend(off + 8 * i for i in range(1 if count < 0 else count))
        if offsets != sorted(offsets):
            raise LayoutError(f"{msgtype}: slots {list(slots)} are not in byte order")
        self.msgtype = msgtype
        self.n_slots = len(offsets)
        self.stamped = stamped
        self.size = len(raw)
        self.buffer = bytearray(raw)
        first = offsets[0] if offsets else 0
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
        while i < self.n_slots:
            j = i
            while j + 1 < self.n_slots and offsets[j + 1] == offsets[j] + 8:
                j += 1
            self._runs.append((offsets[i], struct.Struct(f"<{j - i + 1}d"), i, j + 1))
            i = j + 1
        variable = [(off, off + 8) for off in offsets] + [(p, p + 1) for p in layout.padding]
        if stamped:
            variable.append(STAMP_SPAN)
        variable.sort()
        segments, start = [], 0
        for lo, hi in variable:
            if lo > start:
                segments.append((start, lo))
            start = max(start, hi)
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
        """The ``n_slots`` float values of ``raw`` (check :meth:`matches` first)."""
        return self._values.unpack_from(raw, self._first)

    def pack(self, values: Sequence[float], stamp_ns: int | None = None) -> bytes:
        """Bytes with these values (and stamp), ready for ``publisher.publish``."""
        if stamp_ns is not None:
            write_stamp(self.buffer, stamp_ns)
        if len(values) != self.n_slots:
            raise LayoutError(f"{len(values)} values for {self.n_slots} slots")
        buffer = self.buffer
        for offset, run, lo, hi in self._runs:
            run.pack_into(buffer, offset, *values[lo:hi])
        return bytes(buffer)


def _types(typestore: Any | None) -> Any:
    return (typestore if typestore is not None else graph_typestore()).types


def _header(T: Any, frame_id: str) -> Any:
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
                                    frame_id=frame_id)


def joint_state_layout(names: Sequence[str], *, position: bool = True, velocity: bool = True,
                       effort: bool = True, frame_id: str = "") -> FixedLayout:
    """``sensor_msgs/JointState``: slots = position, velocity, effort (those present)."""
    T = _types(None)
    n = len(names)
    present = {"position": position, "velocity": velocity, "effort": effort}
    arrays = {k: np.zeros(n if flag else 0) for k, flag in present.items()}
    template = T[JOINT_STATE_TYPE](header=_header(T, frame_id), name=list(names), **arrays)
    return FixedLayout(JOINT_STATE_TYPE, template, [k for k, flag in present.items() if flag])


def trajectory_point_layout(names: Sequence[str], frame_id: str = "") -> FixedLayout:
    """``trajectory_msgs/JointTrajectory`` with one point: slots = q, q̇, q̈."""
    T = _types(None)
    n = len(names)
    point = T["trajectory_msgs/msg/JointTrajectoryPoint"](
        positions=np.zeros(n), velocities=np.zeros(n), accelerations=np.zeros(n),
        effort=np.zeros(0), time_from_start=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0))
    template = T[TRAJECTORY_TYPE](header=_header(T, frame_id), joint_names=list(names),
                                  points=[point])
    return FixedLayout(TRAJECTORY_TYPE, template, [
        "points[0].positions", "points[0].velocities", "points[0].accelerations"])


def point_stamped_layout(frame_id: str = "") -> FixedLayout:
    """``geometry_msgs/PointStamped``: slots = x, y, z."""
    T = _types(None)
    template = T[POINT_STAMPED_TYPE](header=_header(T, frame_id),
                                     point=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0))
    return FixedLayout(POINT_STAMPED_TYPE, template, ["point.x", "point.y", "point.z"])


def clock_layout() -> FixedLayout:
    """``rosgraph_msgs/Clock``: the stamp only (no slots: ``pack((), stamp)``)."""
    T = _types(None)
    template = T[CLOCK_TYPE](clock=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0))
    return FixedLayout(CLOCK_TYPE, template, [])


def float_array_layout(labels: Sequence[str]) -> FixedLayout:
    """``std_msgs/Float64MultiArray`` of ``len(labels)`` values, one dimension labelled with
    the comma-joined ``labels`` (no stamp: by convention the first value carries it)."""
    T = _types(None)
    n = len(labels)
    dim = T["std_msgs/msg/MultiArrayDimension"](label=",".join(labels), size=n, stride=n)
    template = T[FLOAT64_ARRAY_TYPE](
        layout=T["std_msgs/msg/MultiArrayLayout"](dim=[dim], data_offset=0), data=np.zeros(n))
    return FixedLayout(FLOAT64_ARRAY_TYPE, template, ["data"], stamped=False)
