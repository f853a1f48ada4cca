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
import uuid
from collections.abc import Callable
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus

from delta_can.bridge import DriveBridge, DriveSetupError
from delta_can.config import BridgeConfig
from delta_can.virtual_drives import VirtualDriveSet


def wait_for(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Poll ``predicate`` every millisecond until true or ``timeout_s`` passed; its last
    value (frames travel in the receive threads, outside the cycle)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.001)
    return predicate()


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

    def messages(self) -> list[can.Message]:
        """Every frame so far, in the order it came."""
        with self._lock:
            return [m for _, m in self.frames]

    def send(self, msg: can.Message) -> None:
        self.bus.send(msg)

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


def assert_configure_refused(drives_robot: Any, bridge_robot: Any, match: str,
                             **bridge_options: Any) -> None:
    """Simulated drives of ``drives_robot`` and a bridge of ``bridge_robot`` (with
    ``bridge_options``) on a fresh virtual channel: the bridge's ``configure`` must raise
    :class:`~delta_can.bridge.DriveSetupError` matching ``match`` (it refuses to start)."""
    channel = f"delta_can_{uuid.uuid4().hex[:10]}"
    drives = VirtualDriveSet(drives_robot)
    bridge = DriveBridge(BridgeConfig.load(interface="virtual", channel=channel,
                                           bus_options=[""], **bridge_options), bridge_robot)
    try:
        drives.connect("virtual", channel)
        drives.boot()
        bridge.connect()
        with pytest.raises(DriveSetupError, match=match):
            bridge.configure()
    finally:
        bridge.close()
        drives.close()
