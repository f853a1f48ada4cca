"""Open rosbag2 bags (MCAP or sqlite3) with ``rosbags``, with one-line errors.

:func:`open_bag` turns every way a bag can be broken (missing path, empty folder, no or
broken ``metadata.yaml``, truncated or random storage file, a bag never closed because
its recorder was killed) into a :class:`delta_bag.errors.BagError` whose message names
the bag and the problem. Reading messages later can still meet corruption; that too
comes out as :class:`~delta_bag.errors.BagFormatError`. No rclpy import here.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.interfaces import MessageDefinitionFormat, Qos
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.storage_mcap import McapReader
from rosbags.typesys import get_types_from_msg

from delta_bag.errors import (
    BagError,
    BagFormatError,
    BagNotFoundError,
    MissingTopicError,
    UnclosedBagError,
    WrongTypeError,
    one_line,
)
from delta_bag.mcap_index import read_channels
from delta_common.cdr import MessageBlock, jazzy_typestore

STORAGE_SUFFIXES = (".mcap", ".db3")
RECOVER_HINT = "python -m delta_bag.recover"


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag, as its metadata describes it."""

    name: str
    msgtype: str
    count: int
    qos: list[Qos] = field(default_factory=list)
    digest: str = ""


@dataclass
class RawTopic:
    """Serialized messages of one topic in bag time order: bag timestamps (ns) and the
    CDR bytes, packed in one :class:`~delta_common.cdr.MessageBlock`."""

    name: str
    msgtype: str
    timestamps: np.ndarray
    block: MessageBlock

    def __len__(self) -> int:
        return len(self.block)

    @property
    def data(self) -> list[bytes]:
        """The messages as a list of bytes (slower than :attr:`block`)."""
        return self.block.messages()


def _reason(exc: BaseException) -> str:
    text = one_line(exc) or type(exc).__name__
    return text.rstrip(".")


class Bag:
    """A rosbag2 bag opened for reading (use :func:`open_bag`)."""

    def __init__(self, path: Path, reader: Reader, typestore: Any) -> None:
        self.path = path
        self._reader = reader
        self.typestore = typestore
        self.connections = list(reader.connections)
        self.topics: dict[str, TopicInfo] = {}
        for conn in self.connections:
            qos = list(getattr(conn.ext, "offered_qos_profiles", []) or [])
            known = self.topics.get(conn.topic)
            if known is not None and known.msgtype != conn.msgtype:
                raise WrongTypeError(
                    f"bag {path}: topic {conn.topic} holds two types, {known.msgtype} and "
                    f"{conn.msgtype}"
                )
            count = conn.msgcount + (known.count if known else 0)
            self.topics[conn.topic] = TopicInfo(conn.topic, conn.msgtype, count, qos, conn.digest)
        custom = getattr(reader, "custom_data", None)
        if custom is None:
            custom = getattr(getattr(reader.storage, "metadata", None), "custom", None)
        self.custom_data: dict[str, str] = {str(k): str(v) for k, v in (custom or {}).items()}
        self.message_count = int(reader.message_count)
        self.start_ns = int(reader.start_time) if self.message_count else 0
        self.end_ns = int(reader.end_time) if self.message_count else 0

    @property
    def name(self) -> str:
        """The bag's folder name (or file stem)."""
        return self.path.stem if self.path.is_file() else self.path.name

    def close(self) -> None:
        """Close the underlying reader."""
        if self._reader.is_open:
            self._reader.close()

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- topics and types -------------------------------------------------------------------
    def require(self, topic: str, msgtype: str | None = None, *, nonempty: bool = True) -> None:
        """:class:`MissingTopicError` unless ``topic`` is in the bag (with messages), and
        :class:`WrongTypeError` unless it has ``msgtype`` (same definition as Jazzy's)."""
        info = self.topics.get(topic)
        if info is None:
            raise MissingTopicError(f"bag {self.path} has no topic {topic}")
        if nonempty and info.count == 0:
            raise MissingTopicError(f"bag {self.path}: topic {topic} has no messages")
        if msgtype is not None and info.msgtype != msgtype:
            raise WrongTypeError(
                f"bag {self.path}: topic {topic} has type {info.msgtype}, expected {msgtype}"
            )
        self.check_definition(topic)

    def check_definition(self, topic: str) -> None:
        """:class:`WrongTypeError` if the bag's definition of the topic's type is not the one
        the typestore knows (the RIHS01 hashes differ), or the type is unknown and the bag
        carries no definition to learn it from."""
        info = self.topics[topic]
        if info.msgtype not in self.typestore.fielddefs:
            self._learn_type(topic)
            return
        expected = self.typestore.hash_rihs01(info.msgtype)
        if info.digest and info.digest.startswith("RIHS01_") and info.digest != expected:
            raise WrongTypeError(
                f"bag {self.path}: topic {topic}: the bag's definition of {info.msgtype} is "
                "not ROS 2 Jazzy's (type hash differs)"
            )

    def _learn_type(self, topic: str) -> None:
        info = self.topics[topic]
        conn = next(c for c in self.connections if c.topic == topic)
        if conn.msgdef.format != MessageDefinitionFormat.MSG or not conn.msgdef.data:
            raise WrongTypeError(
                f"bag {self.path}: topic {topic}: unknown message type {info.msgtype} "
                "and no message definition in the bag"
            )
        try:
            self.typestore.register(get_types_from_msg(conn.msgdef.data, info.msgtype))
        except Exception as exc:
            raise WrongTypeError(
                f"bag {self.path}: topic {topic}: cannot use the bag's definition of "
                f"{info.msgtype}: {_reason(exc)}"
            ) from None

    # -- messages ---------------------------------------------------------------------------
    def iter_raw(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """``(topic, timestamp_ns, cdr_bytes)`` in bag time order; all topics if None."""
        wanted = None if topics is None else set(topics)
        conns = [c for c in self.connections if wanted is None or c.topic in wanted]
        if not conns:
            return
        try:
            for conn, timestamp, data in self._reader.messages(connections=conns):
                yield conn.topic, timestamp, data
        except BagError:
            raise
        except Exception as exc:
            raise BagFormatError(f"bag {self.path} is corrupt: {_reason(exc)}") from None

    def _read_indexed(self, names: list[str]) -> dict[str, RawTopic] | None:
        """Fast path (:mod:`delta_bag.mcap_index`): one indexed MCAP file, no per-message
        compression. None when it does not apply."""
        storage = self._reader.storage
        mcaps = getattr(storage, "storages", [storage])
        if len(mcaps) != 1 or not isinstance(mcaps[0], McapReader):
            return None
        if getattr(getattr(storage, "metadata", None), "compression_mode", None) == "message":
            return None
        mcap = mcaps[0]
        ids = {c.topic: c.id for c in mcap.connections if c.topic in names}
        try:
            found = read_channels(mcap, list(ids.values()))
        except BagError:
            raise
        except Exception as exc:
            raise BagFormatError(f"bag {self.path} is corrupt: {_reason(exc)}") from None
        if found is None:
            return None
        empty = (np.zeros(0, np.int64), MessageBlock.from_list([]))
        return {
            t: RawTopic(t, self.topics[t].msgtype, *found.get(ids.get(t, -1), empty))
            for t in names
        }

    def read_raw(self, topics: Iterable[str]) -> dict[str, RawTopic]:
        """All messages of ``topics`` (each must exist), as :class:`RawTopic` per topic."""
        names = list(dict.fromkeys(topics))
        for name in names:
            if name not in self.topics:
                raise MissingTopicError(f"bag {self.path} has no topic {name}")
        fast = self._read_indexed(names)
        if fast is not None:
            return fast
        stamps: dict[str, list[int]] = {t: [] for t in names}
        datas: dict[str, list[bytes]] = {t: [] for t in names}
        for topic, timestamp, data in self.iter_raw(names):
            stamps[topic].append(timestamp)
            datas[topic].append(data)
        return {
            t: RawTopic(t, self.topics[t].msgtype, np.array(stamps[t], dtype=np.int64),
                        MessageBlock.from_list(datas[t]))
            for t in names
        }


def _storage_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix in STORAGE_SUFFIXES)


def open_bag(path: str | os.PathLike[str], typestore: Any | None = None) -> Bag:
    """Open the bag folder (or single ``.mcap``/``.db3`` file) ``path`` for reading.

    Raises :class:`BagNotFoundError`, :class:`UnclosedBagError` (recorder killed: recover
    it with ``python -m delta_bag.recover``) or :class:`BagFormatError`.
    """
    path = Path(path)
    try:
        exists = path.exists()
        is_dir = path.is_dir()
    except OSError as exc:
        raise BagNotFoundError(f"cannot access {path}: {_reason(exc)}") from None
    if not exists:
        raise BagNotFoundError(f"no bag at {path}: no such file or folder")
    if is_dir:
        try:
            entries = list(path.iterdir())
        except OSError as exc:
            raise BagNotFoundError(f"cannot list bag folder {path}: {_reason(exc)}") from None
        if not entries:
            raise BagFormatError(f"{path} is an empty folder, not a bag")
        if not (path / "metadata.yaml").is_file():
            if _storage_files(path):
                raise UnclosedBagError(
                    f"bag {path} was never closed (no metadata.yaml; recorder killed?): "
                    f"recover it with '{RECOVER_HINT} {path}'"
                )
            raise BagFormatError(f"{path} is not a rosbag2 bag (no metadata.yaml, no storage file)")
    elif path.suffix not in STORAGE_SUFFIXES:
        raise BagNotFoundError(f"{path} is neither a bag folder nor an .mcap/.db3 file")
    try:
        if path.is_file() and path.stat().st_size == 0:
            raise BagFormatError(f"bag file {path} is empty")
        reader = Reader(path)
        reader.open()
    except BagError:
        raise
    except Exception as exc:
        raise BagFormatError(f"cannot read bag {path}: {_reason(exc)}") from None
    try:
        return Bag(path, reader, typestore if typestore is not None else jazzy_typestore())
    except BagError:
        reader.close()
        raise
    except Exception as exc:
        reader.close()
        raise BagFormatError(f"cannot read bag {path}: {_reason(exc)}") from None
