"""Recover a bag whose recorder was killed (SIGKILL, power cut): ``python -m delta_bag.recover``.

A recorder that is killed never writes ``metadata.yaml``, and its MCAP file has no summary
and no footer (its sqlite3 file has no metadata row). Everything flushed before the kill
is still in the storage file (:mod:`delta_bag.recorder` flushes every
``flush_interval_s``): this module reads it record by record up to the last complete one
(MCAP: every complete chunk, read with ``mcap``'s ``StreamReader``; sqlite3: every
committed message), and writes a complete bag with ``rosbags`` — the same job as
``ros2 bag reindex``, which is not available here.

By default the bag is repaired in place: the recovered storage file and ``metadata.yaml``
take the original's place, and the original file is kept beside them with the suffix
``.unclosed`` (``--discard-original`` deletes it). ``--out DIR`` writes a new bag instead.
No rclpy import here.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sqlite3
import struct
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, InvalidMagic
from mcap.records import Channel, DataEnd, Message, Schema
from mcap.stream_reader import StreamReader, read_magic
from rosbags.interfaces import Qos
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import get_types_from_msg

from delta_bag.bagio import STORAGE_SUFFIXES
from delta_bag.errors import EXIT_BAD_INPUT, BagError, BagFormatError, BagNotFoundError
from delta_bag.recorder import BAG_VERSION
from delta_common.cdr import jazzy_typestore

UNCLOSED_SUFFIX = ".unclosed"


@dataclass
class SalvagedTopic:
    """A topic found in an unclosed storage file."""

    name: str
    msgtype: str
    msgdef: str = ""
    qos: list[Qos] = field(default_factory=list)


@dataclass
class Salvage:
    """What an unclosed storage file holds: topics and ``(topic, time, data)`` messages."""

    storage: str
    topics: dict[str, SalvagedTopic]
    messages: list[tuple[str, int, bytes]]
    stopped_at: str = ""


def _qos_of(channel: Channel) -> list[Qos]:
    try:
        return parse_qos(channel.metadata.get("offered_qos_profiles", ""))
    except Exception:  # a missing or damaged QoS string only loses the QoS
        return []


def salvage_mcap(path: Path) -> Salvage:
    """Every complete record of an MCAP file (closed or not), read in order by ``mcap``'s
    :class:`~mcap.stream_reader.StreamReader` up to the first truncated or damaged one
    (a chunk counts whole: a truncated chunk gives none of its messages)."""
    schemas: dict[int, tuple[str, str]] = {}
    channels: dict[int, SalvagedTopic] = {}
    messages: list[tuple[str, int, bytes]] = []
    stopped_at = ""
    with path.open("rb") as stream:
        try:
            read_magic(ReadDataStream(stream))
        except (InvalidMagic, EndOfFile, struct.error):
            raise BagFormatError(f"{path} is not an MCAP file (bad magic)") from None
        stream.seek(0)
        records = StreamReader(stream, record_size_limit=path.stat().st_size).records
        try:
            for record in records:
                if isinstance(record, Schema):
                    schemas[record.id] = (record.name, record.data.decode())
                elif isinstance(record, Channel):
                    if record.schema_id not in schemas:
                        raise ValueError(f"channel {record.topic} refers to unknown schema "
                                         f"{record.schema_id}")
                    msgtype, msgdef = schemas[record.schema_id]
                    channels[record.id] = SalvagedTopic(record.topic, msgtype, msgdef,
                                                        _qos_of(record))
                elif isinstance(record, Message):
                    if record.channel_id not in channels:
                        raise ValueError(f"message on unknown channel {record.channel_id}")
                    messages.append((channels[record.channel_id].name, record.log_time,
                                     record.data))
                elif isinstance(record, DataEnd):
                    stopped_at = "end of data section"  # a closed file: the summary follows
                    break
        except EndOfFile:
            stopped_at = f"record truncated after byte {stream.tell()} (recorder killed)"
        except Exception as exc:  # damaged: mcap, struct, the decompressors raise assorted errors
            stopped_at = f"damaged record before byte {stream.tell()}: {exc}"
    topics = {c.name: c for c in channels.values()}
    return Salvage("mcap", topics, messages, stopped_at)


def salvage_sqlite(path: Path) -> Salvage:
    """Every committed message of a rosbag2 sqlite3 file (a hot journal is rolled back)."""
    try:
        conn = sqlite3.connect(f"file:{path}", uri=True)
        try:
            rows = conn.execute(
                "SELECT id, name, type, offered_qos_profiles FROM topics"
            ).fetchall()
            defs = dict(conn.execute(
                "SELECT topic_type, encoded_message_definition FROM message_definitions"
            ).fetchall())
            by_id = {}
            topics = {}
            for tid, name, msgtype, qos in rows:
                try:
                    profiles = parse_qos(qos)
                except Exception:
                    profiles = []
                topics[name] = by_id[tid] = SalvagedTopic(name, msgtype, defs.get(msgtype, ""),
                                                          profiles)
            messages = [
                (by_id[tid].name, int(ts), bytes(data))
                for tid, ts, data in conn.execute(
                    "SELECT topic_id, timestamp, data FROM messages ORDER BY id"
                )
                if tid in by_id
            ]
        finally:
            conn.close()
    except sqlite3.Error as exc:
        raise BagFormatError(f"{path}: not a readable rosbag2 sqlite3 file: {exc}") from None
    return Salvage("sqlite3", topics, messages)


def _storage_file(bag: Path) -> Path:
    if not bag.exists():
        raise BagNotFoundError(f"no bag at {bag}")
    if not bag.is_dir():
        raise BagNotFoundError(f"{bag} is not a bag folder")
    files = sorted(p for p in bag.iterdir() if p.suffix in STORAGE_SUFFIXES)
    if not files:
        raise BagFormatError(f"{bag} holds no .mcap or .db3 file to recover")
    if len(files) > 1:
        raise BagFormatError(f"{bag} holds several storage files; recover one at a time")
    return files[0]


def salvage(bag: Path) -> Salvage:
    """Scan the storage file of bag folder ``bag``."""
    storage = _storage_file(bag)
    return salvage_mcap(storage) if storage.suffix == ".mcap" else salvage_sqlite(storage)


def _write(salvaged: Salvage, out: Path, custom: dict[str, str] | None) -> None:
    typestore = jazzy_typestore()
    plugin = StoragePlugin.MCAP if salvaged.storage == "mcap" else StoragePlugin.SQLITE3
    writer = Writer(out, version=BAG_VERSION, storage_plugin=plugin)
    for key, value in (custom or {}).items():
        writer.set_custom_data(key, value)
    with writer:
        conns: dict[str, Any] = {}
        for topic in salvaged.topics.values():
            if topic.msgtype not in typestore.fielddefs:
                try:
                    typestore.register(get_types_from_msg(topic.msgdef, topic.msgtype))
                except Exception as exc:
                    raise BagFormatError(
                        f"topic {topic.name}: cannot rebuild the type {topic.msgtype}: {exc}"
                    ) from None
            conns[topic.name] = writer.add_connection(
                topic.name, topic.msgtype, typestore=typestore, offered_qos_profiles=topic.qos
            )
        for name, timestamp, data in salvaged.messages:
            writer.write(conns[name], timestamp, data)


@dataclass
class Recovered:
    """Result of :func:`recover_bag`."""

    path: Path
    messages: int
    topics: int
    original: Path | None
    stopped_at: str


def recover_bag(bag: str | os.PathLike[str], out: str | os.PathLike[str] | None = None,
                *, discard_original: bool = False) -> Recovered:
    """Turn the unclosed bag folder ``bag`` into a complete bag (in place, or at ``out``).

    Raises :class:`BagError` if ``bag`` is closed already, missing, or holds nothing.
    """
    bag = Path(bag)
    if (bag / "metadata.yaml").exists():
        raise BagFormatError(f"bag {bag} is closed already (it has a metadata.yaml)")
    found = salvage(bag)
    if not found.topics:
        raise BagFormatError(f"bag {bag}: no topic could be recovered ({found.stopped_at})")
    if out is not None:
        target = Path(out)
        if target.exists():
            raise BagError(f"{target} exists already; refusing to overwrite it")
        _write(found, target, None)
        return Recovered(target, len(found.messages), len(found.topics), None, found.stopped_at)
    storage = _storage_file(bag)
    scratch = bag.parent / f".{bag.name}.recover-{os.getpid()}"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir()
    try:
        tmp_bag = scratch / bag.name
        _write(found, tmp_bag, None)
        kept = storage.with_name(storage.name + UNCLOSED_SUFFIX)
        storage.replace(kept)
        journal = storage.with_name(storage.name + "-journal")
        if journal.exists():
            journal.replace(kept.with_name(kept.name + "-journal"))
        for item in tmp_bag.iterdir():
            item.replace(bag / item.name)
        if discard_original:
            kept.unlink()
            with contextlib.suppress(FileNotFoundError):
                kept.with_name(kept.name + "-journal").unlink()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return Recovered(bag, len(found.messages), len(found.topics),
                     None if discard_original else kept, found.stopped_at)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m delta_bag.recover BAG [--out DIR] [--discard-original]``."""
    parser = argparse.ArgumentParser(
        prog="python -m delta_bag.recover", description=__doc__.splitlines()[0]
    )
    parser.add_argument("bag", help="bag folder left by a killed recorder")
    parser.add_argument("--out", help="write the recovered bag here instead of in place")
    parser.add_argument("--discard-original", action="store_true",
                        help="delete the unclosed storage file after an in-place recovery")
    args = parser.parse_args(argv)
    try:
        result = recover_bag(args.bag, args.out, discard_original=args.discard_original)
    except BagError as exc:
        print(f"recover: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as exc:
        print(f"recover: error: {args.bag}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    kept = f"; original kept as {result.original}" if result.original else ""
    print(f"recovered {result.messages} messages on {result.topics} topics into "
          f"{result.path}{kept}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
