"""ROS-free core of the recorder: serialized messages in, a rosbag2 bag out (``rosbags``).

:class:`BagRecorder` owns one :class:`rosbags.rosbag2.Writer` and one writer thread. The
subscription callbacks of the node only call :meth:`BagRecorder.write`, which appends the
serialized bytes to a queue and returns at once (a few microseconds); the writer thread
drains the queue into the bag. Nothing is deserialized or re-serialized on the way.

Crash safety (documented in docs/rosbags.md):

* :meth:`BagRecorder.close` (the node calls it on SIGINT/SIGTERM) drains the queue, closes
  the storage and writes ``metadata.yaml``: a complete bag any rosbag2 tool reads.
* Every ``flush_interval_s`` (default 0.5 s) the writer thread makes what it has written so
  far durable against a crash of the process: MCAP closes the open chunk (with its message
  indexes) and flushes the file to the kernel; sqlite3 commits its transaction. After a
  SIGKILL, the bag holds every message written up to the last flush; what was lost is at
  most the last ``flush_interval_s`` of traffic plus what was still queued. Such a bag has
  no ``metadata.yaml`` (and an MCAP without summary/footer): :func:`delta_bag.recover.
  recover_bag` turns it back into a complete bag, like ``ros2 bag reindex``.

The flush reaches into two attributes of the pinned ``rosbags`` 0.11.9 storage writers
(``McapWriter.close_chunk``/``bio``, ``Sqlite3Writer.conn``); they are checked at open.
"""

from __future__ import annotations

import contextlib
import errno
import os
import queue
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rosbags.interfaces import Qos
from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

from delta_bag.errors import RecorderError
from delta_common.cdr import jazzy_typestore

#: Rosbag2 metadata version written (9 is what Jazzy's rosbag2 writes).
BAG_VERSION = 9
#: Default interval between two flushes of the writer thread, seconds.
DEFAULT_FLUSH_INTERVAL_S = 0.5
STORAGE_PLUGINS: dict[str, StoragePlugin] = {
    "mcap": StoragePlugin.MCAP,
    "sqlite3": StoragePlugin.SQLITE3,
}

_STOP = object()
_ADD_TOPIC = object()
_BATCH = object()


def _describe_os_error(exc: OSError, path: Path) -> str:
    if exc.errno == errno.ENOSPC:
        return f"disk full while writing bag {path}"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"cannot write bag {path}: {exc.strerror or exc}"
    return f"I/O error on bag {path}: {exc.strerror or exc}"


@dataclass
class RecordStats:
    """What the recorder did: per-topic counts, losses, queue high-water mark, flushes."""

    received: dict[str, int] = field(default_factory=dict)
    written: dict[str, int] = field(default_factory=dict)
    dropped_after_error: int = 0
    max_queue_length: int = 0
    flushes: int = 0
    error: str | None = None

    def total_written(self) -> int:
        """Messages in the bag."""
        return sum(self.written.values())


class BagRecorder:
    """Write serialized messages of several topics into one new rosbag2 bag.

    Thread-safe for :meth:`add_topic` and :meth:`write` (any thread); all rosbags calls
    happen on the writer thread. Use as a context manager or call :meth:`open` /
    :meth:`close`.

    ``threaded=False``: no writer thread; the caller's thread writes and flushes (with
    :meth:`write_batch`, once per batch). For a recorder composed with other nodes on one
    thread (``delta_compose``): a writer thread would take the GIL from their loops at
    every batch, and make them wait for it up to the interpreter's switch interval (5 ms).

    ``flush_every``: flush also once the open chunk holds that many messages (None: by
    time only). A flush builds the chunk's message index in Python, ~0.35 ms per 1,000
    messages here; on a thread shared with a 1 kHz loop (``threaded=False``) a 0.5 s chunk
    of the graph's ~6 messages per ms was a 1-1.5 ms hole in it every 0.5 s.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        storage: str = "mcap",
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        custom_data: Mapping[str, str] | None = None,
        threaded: bool = True,
        flush_every: int | None = None,
    ) -> None:
        if storage not in STORAGE_PLUGINS:
            raise RecorderError(
                f"unknown storage '{storage}' (choose one of {', '.join(STORAGE_PLUGINS)})"
            )
        if not flush_interval_s > 0.0:
            raise RecorderError(f"flush interval must be > 0 s, got {flush_interval_s}")
        if flush_every is not None and flush_every < 1:
            raise RecorderError(f"flush_every must be >= 1 message, got {flush_every}")
        self.path = Path(path)
        self.storage = storage
        self.flush_interval_s = float(flush_interval_s)
        self.custom_data = dict(custom_data or {})
        self._typestore = jazzy_typestore()
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._topics: dict[str, str] = {}
        self._writer: Writer | None = None
        self._thread: threading.Thread | None = None
        self._connections: dict[str, Any] = {}
        self._error: RecorderError | None = None
        self._closed = False
        self.threaded = threaded
        self._next_flush = 0.0
        self.flush_every = flush_every
        self._unflushed = 0  # messages handed to the writer since the last flush
        self.stats = RecordStats()

    # -- life cycle ---------------------------------------------------------------------
    def open(self) -> BagRecorder:
        """Create the bag folder and start the writer thread; :class:`RecorderError` if the
        bag exists (never overwritten) or the folder cannot be written."""
        if self.path.exists() or self.path.is_symlink():
            raise RecorderError(f"bag {self.path} exists already; refusing to overwrite it")
        parent = self.path.parent
        if not parent.exists():
            try:
                parent.mkdir(parents=True)
            except OSError as exc:
                reason = exc.strerror or str(exc)
                raise RecorderError(f"cannot create bag folder {parent}: {reason}") from None
        if not parent.is_dir():
            raise RecorderError(f"cannot create bag {self.path}: {parent} is not a folder")
        if not self.threaded:
            try:
                self._writer = self._open_writer()
            except RecorderError:
                self._closed = True
                raise
            except Exception as exc:  # sqlite3.OperationalError and the like
                self._closed = True
                raise RecorderError(f"cannot create bag {self.path}: {exc}") from None
            self._next_flush = time.monotonic() + self.flush_interval_s
            return self
        # rosbags' sqlite3 writer must be used from the thread that opened it: the writer
        # thread opens the bag and reports the outcome here.
        opened = threading.Event()
        outcome: list[RecorderError] = []
        self._thread = threading.Thread(
            target=self._run, args=(opened, outcome), name="bag-writer", daemon=True
        )
        self._thread.start()
        opened.wait()
        if outcome:
            self._thread.join()
            self._closed = True
            raise outcome[0]
        return self

    def _open_writer(self) -> Writer:
        writer = Writer(
            self.path, version=BAG_VERSION, storage_plugin=STORAGE_PLUGINS[self.storage]
        )
        for key, value in self.custom_data.items():
            writer.set_custom_data(str(key), str(value))
        try:
            writer.open()
        except WriterError as exc:
            raise RecorderError(f"bag {self.path}: {exc}") from None
        except OSError as exc:
            raise RecorderError(_describe_os_error(exc, self.path)) from None
        storage = writer.storage
        if not (hasattr(storage, "close_chunk") and hasattr(storage, "bio")) and not hasattr(
            storage, "conn"
        ):  # pragma: no cover - another rosbags version
            writer.abort()
            raise RecorderError("this rosbags version has no flushable storage writer")
        return writer

    def __enter__(self) -> BagRecorder:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def error(self) -> RecorderError | None:
        """The error that stopped writing (disk full, I/O error), if any."""
        return self._error

    @property
    def topics(self) -> dict[str, str]:
        """Topics added so far, with their message types."""
        with self._lock:
            return dict(self._topics)

    def queue_length(self) -> int:
        """Messages waiting for the writer thread."""
        return self._queue.qsize()

    # -- producer side (any thread) -----------------------------------------------------
    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Qos] = ()) -> None:
        """Register ``topic`` (before its first :meth:`write`); idempotent for one type."""
        if msgtype not in self._typestore.fielddefs:
            raise RecorderError(f"topic {topic}: message type '{msgtype}' is not a ROS 2 "
                                "Jazzy type known to rosbags")
        with self._lock:
            known = self._topics.get(topic)
            if known is not None:
                if known != msgtype:
                    raise RecorderError(
                        f"topic {topic} already recorded as {known}, not {msgtype}"
                    )
                return
            self._topics[topic] = msgtype
            self.stats.received[topic] = 0
            self.stats.written[topic] = 0
        self._submit((_ADD_TOPIC, topic, msgtype, tuple(offered_qos)))

    def write(self, topic: str, timestamp_ns: int, data: bytes) -> None:
        """Queue one serialized (CDR) message of ``topic`` received at ``timestamp_ns``."""
        self.stats.received[topic] = self.stats.received.get(topic, 0) + 1
        self._submit((topic, timestamp_ns, data))

    def write_batch(self, items: list[tuple[str, int, bytes]]) -> None:
        """Queue ``(topic, timestamp_ns, data)`` messages at once: the writer thread wakes
        once for them all (a polling recorder hands over each poll's messages so; in a
        composed process every wake-up of this thread takes the GIL from the loops)."""
        if not items:
            return
        received = self.stats.received
        for topic, _stamp, _data in items:
            received[topic] = received.get(topic, 0) + 1
        self._submit((_BATCH, items))

    def _submit(self, item: tuple[Any, ...]) -> None:
        """To the writer thread, or (``threaded=False``) written here and now."""
        if self.threaded:
            self._queue.put(item)
            return
        writer = self._writer
        if writer is None or self._closed:
            raise RecorderError(f"bag {self.path} is not open")
        if item[0] is _BATCH:
            for message in item[1]:
                self._handle(writer, message)
            if len(item[1]) > self.stats.max_queue_length:
                self.stats.max_queue_length = len(item[1])
            self._unflushed += len(item[1])
        else:
            self._handle(writer, item)
            self._unflushed += 1
        if self._flush_due(self._next_flush):
            self._flush(writer)
            self._next_flush = time.monotonic() + self.flush_interval_s

    def _flush_due(self, next_flush: float) -> bool:
        """The flush interval is over, or the open chunk holds ``flush_every`` messages."""
        return time.monotonic() >= next_flush or (
            self.flush_every is not None and self._unflushed >= self.flush_every)

    def close(self, timeout_s: float | None = None) -> RecordStats:
        """Drain the queue, close the bag (metadata.yaml written), stop the thread.

        Idempotent. Raises :class:`RecorderError` if writing failed at any time; the bag is
        then closed as far as the storage allows.
        """
        if not self._closed and self._thread is not None:
            self._closed = True
            self._queue.put(_STOP)
            self._thread.join(timeout_s)
        if not self._closed and not self.threaded and self._writer is not None:
            self._closed = True
            self._finish(self._writer)
        self._closed = True
        if self._error is not None:
            raise self._error
        return self.stats

    # -- writer thread --------------------------------------------------------------------
    def _run(self, opened: threading.Event, outcome: list[RecorderError]) -> None:
        try:
            writer = self._writer = self._open_writer()
        except RecorderError as exc:
            outcome.append(exc)
            opened.set()
            return
        except Exception as exc:  # sqlite3.OperationalError and the like
            outcome.append(RecorderError(f"cannot create bag {self.path}: {exc}"))
            opened.set()
            return
        opened.set()
        next_flush = time.monotonic() + self.flush_interval_s
        get = self._queue.get
        stop = False
        while not stop:
            timeout = max(0.0, next_flush - time.monotonic())
            try:
                item = get(timeout=timeout)
            except queue.Empty:
                item = None
            batch = 0
            while item is not None:
                if item is _STOP:
                    stop = True
                    break
                if item[0] is _BATCH:
                    for message in item[1]:
                        self._handle(writer, message)
                    batch += len(item[1])
                else:
                    self._handle(writer, item)
                    batch += 1
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    item = None
            if batch > self.stats.max_queue_length:
                self.stats.max_queue_length = batch
            self._unflushed += batch
            if self._flush_due(next_flush):
                self._flush(writer)
                next_flush = time.monotonic() + self.flush_interval_s
        self._finish(writer)

    def _handle(self, writer: Writer, item: tuple[Any, ...]) -> None:
        if self._error is not None:
            if item[0] is not _ADD_TOPIC:
                self.stats.dropped_after_error += 1
            return
        try:
            if item[0] is _ADD_TOPIC:
                _, topic, msgtype, qos = item
                self._connections[topic] = writer.add_connection(
                    topic, msgtype, typestore=self._typestore, offered_qos_profiles=list(qos)
                )
                return
            topic, timestamp_ns, data = item
            connection = self._connections.get(topic)
            if connection is None:
                raise RecorderError(f"message on topic {topic} that was never added")
            writer.write(connection, int(timestamp_ns), data)
            self.stats.written[topic] += 1
        except OSError as exc:
            self._fail(RecorderError(_describe_os_error(exc, self.path)))
        except RecorderError as exc:
            self._fail(exc)
        except Exception as exc:  # rosbags/sqlite errors become one line
            self._fail(RecorderError(f"cannot write bag {self.path}: {exc}"))

    def _flush(self, writer: Writer) -> None:
        storage = writer.storage
        if storage is None or self._error is not None:
            return
        self._unflushed = 0
        try:
            if hasattr(storage, "close_chunk"):
                if storage.chunk.msgs:
                    storage.close_chunk()
                storage.bio.flush()
            else:
                storage.conn.commit()
            self.stats.flushes += 1
        except OSError as exc:
            self._fail(RecorderError(_describe_os_error(exc, self.path)))
        except Exception as exc:  # sqlite3.OperationalError (disk full) etc.
            self._fail(RecorderError(f"cannot flush bag {self.path}: {exc}"))

    def _finish(self, writer: Writer) -> None:
        if writer.storage is None:
            return
        if self._error is None:
            try:
                writer.close()
                return
            except OSError as exc:
                self._fail(RecorderError(_describe_os_error(exc, self.path)))
            except Exception as exc:
                self._fail(RecorderError(f"cannot close bag {self.path}: {exc}"))
        # Failed: flush what can be flushed so that recover_bag() finds it, then abort.
        try:
            storage = writer.storage
            if storage is not None and hasattr(storage, "close_chunk"):
                storage.bio.flush()
            elif storage is not None:
                storage.conn.commit()
        except Exception:  # best effort after a failure
            pass
        with contextlib.suppress(Exception):
            writer.abort()

    def _fail(self, error: RecorderError) -> None:
        if self._error is None:
            self._error = error
            self.stats.error = str(error)
