"""Loop diagnostics of a node on ``/diagnostics`` once a second. Uses rclpy message types.

A node calls :meth:`LoopDiagnostics.tick` once per loop iteration (one step), and
:meth:`LoopDiagnostics.latency_ns` / :meth:`LoopDiagnostics.count` when it has a latency
sample or an event to count. The hot path only writes an integer into a preallocated numpy
ring buffer and bumps Python integers: no list growth, no message building. Once per
``publish_period_s`` (checked inside ``tick``) it publishes a
``diagnostic_msgs/DiagnosticArray`` with one ``DiagnosticStatus`` (name ``<node>: loop``)
holding, over the samples since the previous report:

* ``loop rate [Hz]``: ticks per wall second;
* ``period p50/p99/max [us]``: time between consecutive ticks;
* ``jitter p50/p99/max [us]``: ``|period - nominal|``, nominal = ``nominal_period_s``
  (realtime mode, e.g. 1 ms) or the median period of the window (lockstep);
* ``latency p50/p99/max [us]``: the latency samples given (e.g. state stamp to command);
* one key per counter (``rejected messages``, ``watchdog trips`` and any other), as totals,
  and ``steps``: ticks since start; plus any ``set_value`` key.

The level is OK, or WARN when the rate is below ``min_rate_hz``, when a counter listed in
``warn_counters`` grew since the last report, or when no tick happened in the window.

Usage::

    diag = LoopDiagnostics(node, nominal_period_s=1e-3, min_rate_hz=900.0)
    while True:
        loop.wait(0.1)
        ...
        if reason:
            diag.count(REJECTED)
        diag.latency_ns(now_ns - stamp_ns)
        diag.tick()
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from delta_common.qos import DIAGNOSTICS, diagnostics_qos

REJECTED = "rejected messages"
WATCHDOG_TRIPS = "watchdog trips"
DEFAULT_WINDOW = 8192
LEVEL_OK = DiagnosticStatus.OK
LEVEL_WARN = DiagnosticStatus.WARN
LEVEL_ERROR = DiagnosticStatus.ERROR


class DiagnosticsError(ValueError):
    """Bad diagnostics settings (window, period) or an unknown counter."""


class RingBuffer:
    """Preallocated int64 samples; ``push`` overwrites the oldest once full."""

    def __init__(self, size: int) -> None:
        if size < 1:
            raise DiagnosticsError(f"ring buffer size must be positive: {size}")
        self.data = np.zeros(size, dtype=np.int64)
        self.size = size
        self.index = 0
        self.since_mark = 0

    def push(self, value: int) -> None:
        """Store one sample (the hot path: one numpy item assignment)."""
        i = self.index
        self.data[i] = value
        i += 1
        self.index = 0 if i == self.size else i
        self.since_mark += 1

    def window(self) -> np.ndarray:
        """The samples since the last :meth:`mark` (at most ``size``), oldest first."""
        n = min(self.since_mark, self.size)
        if n == 0:
            return self.data[:0].copy()
        start = self.index - n
        if start >= 0:
            return self.data[start:self.index].copy()
        return np.concatenate((self.data[start:], self.data[: self.index]))

    def mark(self) -> None:
        """Start a new window."""
        self.since_mark = 0


def _quantile_sorted(ordered: np.ndarray, q: float) -> float:
    """Linear-interpolated quantile of an ascending array (numpy's default method)."""
    position = q * (ordered.size - 1)
    lo = int(position)
    hi = min(lo + 1, ordered.size - 1)
    frac = position - lo
    return float(ordered[lo]) + (float(ordered[hi]) - float(ordered[lo])) * frac


def percentiles_us(samples_ns: np.ndarray) -> tuple[float, float, float]:
    """``(p50, p99, max)`` in microseconds (NaN for no samples); one sort, no quantile calls."""
    if samples_ns.size == 0:
        return (float("nan"),) * 3
    ordered = np.sort(samples_ns)
    return (
        _quantile_sorted(ordered, 0.50) / 1e3,
        _quantile_sorted(ordered, 0.99) / 1e3,
        float(ordered[-1]) / 1e3,
    )


def _level_bytes(level: int | bytes) -> bytes:
    if isinstance(level, bytes):
        return level
    if not 0 <= int(level) <= 3:
        raise DiagnosticsError(f"diagnostic level must be 0..3: {level}")
    return bytes([int(level)])


def _fmt(value: float) -> str:
    return "nan" if value != value else f"{value:.1f}"


class LoopDiagnostics:
    """Per-step timing and counters of one node loop, published on ``/diagnostics``."""

    def __init__(
        self,
        node: Any,
        *,
        status_name: str | None = None,
        hardware_id: str = "",
        publish_period_s: float = 1.0,
        nominal_period_s: float | None = None,
        min_rate_hz: float | None = None,
        counters: Iterable[str] = (REJECTED, WATCHDOG_TRIPS),
        warn_counters: Iterable[str] = (WATCHDOG_TRIPS,),
        window: int = DEFAULT_WINDOW,
        clock_ns: Callable[[], int] = time.perf_counter_ns,
        publisher: Any = None,
    ) -> None:
        if publish_period_s <= 0:
            raise DiagnosticsError(f"publish period must be positive: {publish_period_s}")
        self.node = node
        self.status_name = status_name or f"{node.get_name()}: loop"
        self.hardware_id = hardware_id or node.get_name()
        self.publish_period_ns = int(publish_period_s * 1e9)
        self.nominal_period_ns = (
            None if nominal_period_s is None else round(nominal_period_s * 1e9)
        )
        self.min_rate_hz = min_rate_hz
        self._clock_ns = clock_ns
        self.periods = RingBuffer(window)
        self.latencies = RingBuffer(window)
        self.counters: dict[str, int] = {name: 0 for name in counters}
        self._reported_counters = dict(self.counters)
        self.warn_counters = tuple(warn_counters)
        self.values: dict[str, str] = {}
        self.steps = 0
        self._last_tick_ns: int | None = None
        self._window_start_ns = clock_ns()
        self._window_ticks = 0
        self._next_publish_ns = self._window_start_ns + self.publish_period_ns
        self._status_override: tuple[bytes, str] | None = None
        self.publisher = publisher or node.create_publisher(
            DiagnosticArray, DIAGNOSTICS, diagnostics_qos()
        )
        self.published = 0
        # One preallocated report, refilled each time (published synchronously).
        status = DiagnosticStatus()
        status.name = self.status_name
        status.hardware_id = self.hardware_id
        self._report = DiagnosticArray()
        self._report.status = [status]
        self._report_keys: list[str] = []

    # -- hot path -------------------------------------------------------------------------
    def tick(self, now_ns: int | None = None) -> None:
        """One loop iteration done; publishes the report when it is due."""
        now = self._clock_ns() if now_ns is None else now_ns
        last = self._last_tick_ns
        if last is not None:
            self.periods.push(now - last)
        self._last_tick_ns = now
        self.steps += 1
        self._window_ticks += 1
        if now >= self._next_publish_ns:
            self.publish(now)

    def latency_ns(self, latency: int) -> None:
        """One latency sample, nanoseconds."""
        self.latencies.push(latency)

    def count(self, counter: str, n: int = 1) -> None:
        """Add ``n`` to a counter declared at construction (DiagnosticsError otherwise)."""
        try:
            self.counters[counter] += n
        except KeyError:
            raise DiagnosticsError(f"unknown diagnostics counter '{counter}'") from None

    # -- occasional ------------------------------------------------------------------------
    def set_value(self, key: str, value: Any) -> None:
        """An extra key shown in every report (e.g. ``mode``)."""
        self.values[key] = str(value)

    def set_status(self, level: int | bytes, message: str) -> None:
        """Force the level (``LEVEL_*`` or 0..3) and message of the next reports."""
        self._status_override = (_level_bytes(level), message)

    def clear_status(self) -> None:
        """Back to the automatic level."""
        self._status_override = None

    def build(self, now_ns: int | None = None) -> DiagnosticArray:
        """The report of the current window (and start a new window).

        The same message object is refilled by every call: copy what you keep.
        """
        now = self._clock_ns() if now_ns is None else now_ns
        elapsed_s = max(now - self._window_start_ns, 1) / 1e9
        rate = self._window_ticks / elapsed_s
        periods = self.periods.window()
        latencies = self.latencies.window()
        if periods.size:
            nominal = (
                self.nominal_period_ns
                if self.nominal_period_ns is not None
                else int(_quantile_sorted(np.sort(periods), 0.5))
            )
            jitter = np.abs(periods - nominal)
        else:
            jitter = periods
        period_stats = percentiles_us(periods)
        jitter_stats = percentiles_us(jitter)
        latency_stats = percentiles_us(latencies)

        level: bytes = LEVEL_OK
        message = "ok"
        problems = []
        if self._window_ticks == 0:
            problems.append("no loop iterations")
        elif self.min_rate_hz is not None and rate < self.min_rate_hz:
            problems.append(f"rate {rate:.0f} Hz below {self.min_rate_hz:.0f} Hz")
        for name in self.warn_counters:
            grown = self.counters.get(name, 0) - self._reported_counters.get(name, 0)
            if grown > 0:
                problems.append(f"{grown} {name}")
        if problems:
            level, message = LEVEL_WARN, "; ".join(problems)
        if self._status_override is not None:
            level, message = self._status_override

        pairs = [
            ("loop rate [Hz]", f"{rate:.1f}"),
            ("period p50 [us]", _fmt(period_stats[0])),
            ("period p99 [us]", _fmt(period_stats[1])),
            ("period max [us]", _fmt(period_stats[2])),
            ("jitter p50 [us]", _fmt(jitter_stats[0])),
            ("jitter p99 [us]", _fmt(jitter_stats[1])),
            ("jitter max [us]", _fmt(jitter_stats[2])),
            ("latency p50 [us]", _fmt(latency_stats[0])),
            ("latency p99 [us]", _fmt(latency_stats[1])),
            ("latency max [us]", _fmt(latency_stats[2])),
            ("steps", str(self.steps)),
        ]
        pairs += [(name, str(value)) for name, value in self.counters.items()]
        pairs += list(self.values.items())

        report = self._report
        status = report.status[0]
        keys = [k for k, _ in pairs]
        if keys != self._report_keys:  # first report, or set_value added a key
            status.values = [KeyValue(key=k, value="") for k in keys]
            self._report_keys = keys
        for key_value, (_, value) in zip(status.values, pairs, strict=True):
            key_value.value = value
        status.level = level
        status.message = message
        report.header.stamp = self.node.get_clock().now().to_msg()
        self.periods.mark()
        self.latencies.mark()
        self._window_start_ns = now
        self._window_ticks = 0
        self._reported_counters = dict(self.counters)
        return report

    def publish(self, now_ns: int | None = None) -> DiagnosticArray:
        """Build and publish the report now; schedules the next one a period later."""
        now = self._clock_ns() if now_ns is None else now_ns
        report = self.build(now)
        self.publisher.publish(report)
        self.published += 1
        self._next_publish_ns = now + self.publish_period_ns
        return report


def status_values(report: DiagnosticArray, index: int = 0) -> dict[str, str]:
    """The key/values of ``report.status[index]`` as a dict (for tests and analysis)."""
    return {kv.key: kv.value for kv in report.status[index].values}


class RejectionLog:
    """Rejected input, counted on ``/diagnostics`` and logged at most once a period.

    A flood of bad messages must not cost a log line each (issue 13): :meth:`reject` bumps
    the node's counter (an integer) and keeps the latest reason; a line ``rejected
    <topic>: <reason> (<n> since the last line)`` is written for the first rejection and
    then at most once per ``period_s`` per topic. ``detail`` is formatted only when a line
    is written, so a caller can pass a constant reason and a number (a stamp) and pay
    nothing per message for text.
    """

    def __init__(self, logger: Any, diagnostics: LoopDiagnostics, period_s: float = 1.0,
                 clock_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.logger = logger
        self.diagnostics = diagnostics
        self.period_ns = int(period_s * 1e9)
        self._clock_ns = clock_ns
        # topic -> [rejections since the last line, reason, detail, next line due (ns)]
        self._topics: dict[str, list[Any]] = {}
        self.lines = 0

    def reject(self, topic: str, reason: str, detail: Any = None,
               counter: str = REJECTED) -> None:
        """Count one rejected message of ``topic`` (``counter``: the diagnostics key)."""
        self.diagnostics.count(counter)
        entry = self._topics.get(topic)
        if entry is None:
            entry = self._topics[topic] = [0, "", None, 0]
        entry[0] += 1
        entry[1] = reason
        entry[2] = detail
        now = self._clock_ns()
        if now >= entry[3]:
            self._write(topic, entry)
            entry[3] = now + self.period_ns

    def _write(self, topic: str, entry: list[Any]) -> None:
        count, reason, detail = entry[0], entry[1], entry[2]
        text = reason if detail is None else f"{reason} ({detail})"
        more = f" ({count} since the last line)" if count > 1 else ""
        self.logger.warning(f"rejected {topic}: {text}{more}")
        entry[0] = 0
        self.lines += 1
