"""Read whole topics of an indexed MCAP file through its message indexes, at NumPy speed.

``rosbags`` opens the file and parses its summary (channels, chunk indexes); reading
messages through :meth:`rosbags.rosbag2.Reader.messages` then costs ~8 µs per message
(every record of every chunk is parsed in Python, sorted, and heap-merged), 3 s for a
60 s bag of the graph. An MCAP chunk is followed by one *message index* record per
channel: the (log time, offset) of each of that channel's messages in the chunk. This
module reads those indexes with ``np.frombuffer``, checks every referenced record
(opcode, channel, bounds) with vectorized comparisons, and returns the message payloads
of a topic as one byte buffer with start offsets and lengths
(:class:`delta_common.cdr.MessageBlock`), never touching the other topics' records.

Any inconsistency raises :class:`delta_bag.errors.BagFormatError`; a file without
message indexes makes :func:`read_channels` return None (the caller then uses
``rosbags``). No rclpy import here.
"""

from __future__ import annotations

import struct
from collections.abc import Collection
from typing import Any, BinaryIO

import numpy as np
from mcap.opcode import Opcode
from rosbags.rosbag2.storage_mcap import decompress

from delta_bag.errors import BagFormatError
from delta_common.cdr import MessageBlock

#: Message record: opcode(1) length(8) channel(2) sequence(4) log_time(8) publish_time(8).
_MESSAGE_HEADER = 1 + 8 + 22
_CHUNK_FIXED = 1 + 8 + 8 + 8 + 8 + 4  # op, length, start, end, uncompressed size, crc


def _read_exact(bio: BinaryIO, offset: int, size: int, what: str) -> bytes:
    bio.seek(offset)
    data = bio.read(size)
    if len(data) != size:
        raise BagFormatError(f"MCAP file truncated: {what} at byte {offset} is incomplete")
    return data


def _gather_u64(buf: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(buf[offsets[:, None] + np.arange(8)]).view("<u8")[:, 0]


def _gather_u16(buf: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(buf[offsets[:, None] + np.arange(2)]).view("<u2")[:, 0]


def read_channels(
    mcap: Any, channel_ids: Collection[int]
) -> dict[int, tuple[np.ndarray, MessageBlock]] | None:
    """``{channel id: (log times ns, messages)}`` of an open ``rosbags`` McapReader, in
    time order (stable), or None if its chunks carry no message indexes."""
    wanted = set(channel_ids)
    chunks = [c for c in mcap.chunks if any(c.channel_count.get(i, 0) for i in wanted)]
    if not mcap.chunks or any(not c.message_index_offsets for c in chunks):
        return None
    bio = mcap.bio
    parts: list[np.ndarray] = []
    base = 0
    found: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {i: [] for i in wanted}
    for chunk in chunks:
        head = _read_exact(bio, chunk.chunk_start_offset, _CHUNK_FIXED, "chunk header")
        op, length, _t0, _t1, size, crc = struct.unpack("<BQQQQI", head)
        if (op != Opcode.CHUNK or length + 9 != chunk.chunk_length
                or size != chunk.uncompressed_size):
            raise BagFormatError(f"MCAP chunk at byte {chunk.chunk_start_offset} does not match "
                                 "the file's chunk index")
        data_at = chunk.chunk_start_offset + _CHUNK_FIXED + 4 + len(chunk.compression) + 8
        compressed = _read_exact(bio, data_at, chunk.compressed_size, "chunk data")
        try:
            raw = decompress(compressed, chunk.compression, chunk.uncompressed_size, crc)
        except Exception as exc:
            raise BagFormatError(f"MCAP chunk at byte {chunk.chunk_start_offset}: {exc}") from None
        buf = np.frombuffer(raw, dtype=np.uint8)
        for cid in wanted:
            index_at = chunk.message_index_offsets.get(cid)
            if index_at is None:
                continue
            head = _read_exact(bio, index_at, 1 + 8 + 2 + 4, "message index")
            op, _length, channel, size = struct.unpack("<BQHI", head)
            if op != Opcode.MESSAGE_INDEX or channel != cid or size % 16:
                raise BagFormatError(f"MCAP message index at byte {index_at} is damaged")
            pairs = np.frombuffer(_read_exact(bio, index_at + 15, size, "message index"),
                                  dtype="<u8").reshape(-1, 2)
            offsets = pairs[:, 1].astype(np.int64)
            if offsets.size == 0:
                continue
            if np.any(offsets < 0) or np.any(offsets + _MESSAGE_HEADER > buf.size):
                raise BagFormatError(f"MCAP message index at byte {index_at} points outside "
                                     "its chunk")
            if np.any(buf[offsets] != Opcode.MESSAGE) or np.any(
                _gather_u16(buf, offsets + 9) != cid
            ):
                raise BagFormatError(f"MCAP message index at byte {index_at} does not match "
                                     "its chunk's records")
            lengths = _gather_u64(buf, offsets + 1).astype(np.int64) - 22
            starts = offsets + _MESSAGE_HEADER
            if np.any(lengths < 0) or np.any(starts + lengths > buf.size):
                raise BagFormatError(f"MCAP chunk at byte {chunk.chunk_start_offset} holds a "
                                     "message record beyond its end")
            times = _gather_u64(buf, offsets + 15).astype(np.int64)
            found[cid].append((times, starts + base, lengths))
        parts.append(buf)
        base += buf.size
    whole = np.concatenate(parts) if len(parts) > 1 else (parts[0] if parts else
                                                          np.zeros(0, np.uint8))
    out: dict[int, tuple[np.ndarray, MessageBlock]] = {}
    for cid, pieces in found.items():
        if pieces:
            times = np.concatenate([p[0] for p in pieces])
            starts = np.concatenate([p[1] for p in pieces])
            lengths = np.concatenate([p[2] for p in pieces])
        else:
            times = starts = lengths = np.zeros(0, dtype=np.int64)
        order = np.argsort(times, kind="stable")
        out[cid] = (times[order], MessageBlock(whole, starts[order], lengths[order]))
    return out
