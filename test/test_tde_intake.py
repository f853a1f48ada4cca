"""Issue 13, intake: a message that will be rejected costs O(1) and no log line each.

* The simulator's :class:`CommandGate` rejects a command by its stamp before decoding it
  (a command with a wrong stamp and a payload that would not even decode is rejected for
  its stamp), and keeps the newest valid command in realtime.
* :class:`RejectionLog` counts every rejection on ``/diagnostics`` and writes at most one
  log line a period per topic, with the count since the last line.
* The cost per rejected command, measured here on this machine (printed), is a few
  microseconds, flat in the flood's size.
"""

from __future__ import annotations

import os
import time

import pytest

from delta_common.cdr import peek_stamp_ns
from delta_common.diagnostics import REJECTED, LoopDiagnostics, RejectionLog
from delta_common.messages import effort_command_codec
from delta_common.processes import lease_domain_id
from delta_sim.node import IN_THE_FUTURE, NOT_AWAITED, NOT_NEWER, CommandGate

MS = 1_000_000
LAYOUT = effort_command_codec().layout


def _command(stamp: int, values=(0.1, 0.2, 0.3)) -> bytes:
    return LAYOUT.pack(list(values), stamp)


def test_peek_reads_the_stamp_of_any_stamped_cdr_and_refuses_the_rest() -> None:
    assert peek_stamp_ns(_command(1_234_567_891)) == 1_234_567_891
    assert peek_stamp_ns(b"\x00\x01\x00\x00") is None            # too short for a stamp
    big_endian = b"\x00\x00\x00\x00" + _command(5)[4:]
    assert peek_stamp_ns(big_endian) is None                       # only a decode can tell
    assert peek_stamp_ns(b"\x00\x01\x00\x00" + (1).to_bytes(4, "little")
                         + (2_000_000_000).to_bytes(4, "little")) is None  # nanosec >= 1e9


def test_gate_rejects_by_stamp_before_decoding() -> None:
    gate = CommandGate(watchdog_ns=5 * MS)
    # A header with a wrong stamp and garbage after it: rejected for the stamp, never
    # decoded (decoding would say "cannot deserialize").
    garbage = _command(900 * MS)[:12] + b"\xff" * 40
    assert gate.offer(garbage, newest_allowed_ns=10 * MS) == IN_THE_FUTURE
    assert gate.offer(garbage, expected_ns=10 * MS) == NOT_AWAITED
    assert gate.last_stamp_ns == 900 * MS
    # With the awaited stamp the same bytes are decoded, and refused for their content.
    awaited = _command(10 * MS)[:12] + b"\xff" * 40
    assert "cannot deserialize" in gate.offer(awaited, expected_ns=10 * MS)


def test_gate_keeps_the_newest_valid_command_in_realtime() -> None:
    gate = CommandGate(watchdog_ns=5 * MS)
    assert gate.offer(_command(3 * MS, (0.3, 0.3, 0.3)), newest_allowed_ns=5 * MS) is None
    assert gate.offer(_command(2 * MS), newest_allowed_ns=5 * MS) == NOT_NEWER
    assert gate.offer(_command(9 * MS), newest_allowed_ns=5 * MS) == IN_THE_FUTURE
    assert gate.offer(_command(4 * MS, (0.4, 0.4, 0.4)), newest_allowed_ns=5 * MS) is None
    assert gate.stamp_ns == 4 * MS and gate.torque.tolist() == [0.4, 0.4, 0.4]
    nan = _command(5 * MS, (float("nan"), 0.0, 0.0))
    assert "not finite" in gate.offer(nan, newest_allowed_ns=5 * MS)
    assert gate.stamp_ns == 4 * MS  # the rejected one changed nothing


def test_rejecting_a_flood_costs_microseconds_per_message_flat_in_its_size() -> None:
    gate = CommandGate(watchdog_ns=5 * MS)
    gate.offer(_command(1000 * MS), newest_allowed_ns=1000 * MS)
    rogue = [_command(500 * MS), _command(10**12)]  # stale and far ahead, as the flood test
    per_message = {}
    for n in (1_000, 20_000):
        started = time.perf_counter()
        for i in range(n):
            gate.offer(rogue[i & 1], newest_allowed_ns=1001 * MS)
        per_message[n] = (time.perf_counter() - started) / n * 1e6
    print(f"load {os.getloadavg()[0]:.1f}: CommandGate.offer of a rejected command "
          f"{per_message[1_000]:.2f} us (1k), {per_message[20_000]:.2f} us (20k)")
    assert gate.stamp_ns == 1000 * MS
    # O(1): 20 times the flood, not more time per message (generous for a loaded machine).
    assert per_message[20_000] < 3 * per_message[1_000] + 5.0


class _Lines:
    """A logger that keeps the lines (what the node's logger would print)."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def warning(self, text: str) -> None:
        self.lines.append(text)


@pytest.fixture(scope="module")
def node():
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    with lease_domain_id(range(110, 120)) as domain:
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        made = rclpy.create_node("rejection_log_test", context=context,
                                 start_parameter_services=False)
        yield made
        made.destroy_node()
        rclpy.try_shutdown(context=context)


def test_rejection_log_counts_each_and_writes_a_line_a_second(node) -> None:
    now = {"ns": 0}
    diag = LoopDiagnostics(node, publish_period_s=100.0)
    lines = _Lines()
    log = RejectionLog(lines, diag, period_s=1.0, clock_ns=lambda: now["ns"])
    for i in range(5000):
        now["ns"] = i * 200_000  # 5000 messages a second for one second
        log.reject("/effort_command", IN_THE_FUTURE, f"stamp {i}")
    assert diag.counters[REJECTED] == 5000
    assert len(lines.lines) == 1  # the first one, then nothing for a second
    assert lines.lines[0] == f"rejected /effort_command: {IN_THE_FUTURE} (stamp 0)"
    now["ns"] = 1_000_000_000
    log.reject("/effort_command", NOT_NEWER, "stamp 5000")
    assert len(lines.lines) == 2
    assert lines.lines[1] == (f"rejected /effort_command: {NOT_NEWER} (stamp 5000) "
                              "(5000 since the last line)")
    log.reject("/joint_states", "stale", counter=REJECTED)  # its own throttle per topic
    assert len(lines.lines) == 3 and diag.counters[REJECTED] == 5002
