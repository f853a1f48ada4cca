"""Columnar decoding of many CDR messages of one type at NumPy speed.

A 60 s bag of the graph at 1 kHz holds ~60 000 messages per topic; deserializing them
one by one with ``rosbags`` costs ~9 µs each. But consecutive messages of a topic nearly
always share one byte layout (same joint names, same array lengths), so the layout of
one message, worked out from the ``rosbags`` type definitions, is the layout of all the
messages whose every length prefix (strings, sequences) has the same value at the same
offset. :func:`decode_columns` groups the messages that way, checks the prefixes of
all of them with a few vectorized comparisons, and cuts the numeric fields out of a
``(messages, bytes)`` array as columns. Messages of another layout start a group of
their own; non-little-endian CDR falls back to ``rosbags`` deserialization, message by
message. The result is identical to ``rosbags`` (tested field by field).

Field paths: ``header.stamp.sec``, ``position``, ``points[0].positions``, ``point.x``.
No rclpy import here.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from rosbags.interfaces import Nodetype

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
    return Layout(len(raw), tuple(walker.prefixes), walker.numeric, walker.strings)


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
