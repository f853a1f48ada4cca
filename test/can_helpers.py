"""Helpers of the CAN tests: a frame recorder and a recording python-can bus.

:class:`RecordingVirtualBus` is python-can's real ``VirtualBus`` (frames really travel)
that also records the calls the bridge makes on it which have no effect on a virtual bus:
``send_periodic`` (on socketcan the kernel's broadcast manager; this machine has no vcan
module, so the kernel path itself cannot run here: the recorder shows what the bridge asks
of it, and python-can's thread-based task sends the SYNCs meanwhile) and
``flush_tx_buffer`` (a virtual bus has no TX queue).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import can
from can.interfaces.virtual import VirtualBus


class RecordingVirtualBus(VirtualBus):
    """A VirtualBus that records ``send_periodic`` calls, their stops and TX flushes."""

    def __init__(self, channel: str, **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self.periodic_calls: list[dict[str, Any]] = []
        self.periodic_stops = 0
        self.flushes = 0

    def _send_periodic_internal(self, msgs: Any, period: float, duration: float | None = None,
                                autostart: bool = True,
                                modifier_callback: Callable[[can.Message], None] | None = None,
                                ) -> Any:
        messages = [msgs] if isinstance(msgs, can.Message) else list(msgs)
        self.periodic_calls.append({"messages": messages, "period": period,
                                    "duration": duration,
                                    "modifier_callback": modifier_callback})
        task = super()._send_periodic_internal(msgs, period, duration, autostart,
                                               modifier_callback)
        original_stop = task.stop

        def stop() -> None:
            self.periodic_stops += 1
            original_stop()

        task.stop = stop  # type: ignore[method-assign]
        return task

    def flush_tx_buffer(self) -> None:
        self.flushes += 1


class FrameRecorder:
    """An independent bus on a virtual channel that keeps every frame with its wall time."""

    def __init__(self, channel: str, interface: str = "virtual", **kwargs: Any) -> None:
        self.bus = can.Bus(interface=interface, channel=channel, **kwargs)
        self.frames: list[tuple[float, can.Message]] = []
        self._lock = threading.Lock()
        self.notifier = can.Notifier(self.bus, [self._on_message], timeout=0.05)

    def _on_message(self, msg: can.Message) -> None:
        with self._lock:
            self.frames.append((time.time(), msg))

    def of(self, cob_id: int, since: float = 0.0) -> list[tuple[float, can.Message]]:
        with self._lock:
            return [(t, m) for t, m in self.frames if m.arbitration_id == cob_id and t >= since]

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()
