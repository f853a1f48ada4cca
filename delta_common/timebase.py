"""The one time base of every run: step ``k`` happens at ``k * period_ns`` nanoseconds.

Headless runs, the simulator, the trajectory and the controller nodes all turn step
indices and message stamps into seconds with these functions, so that the same step gives
bit-identical floating-point times everywhere (a requirement of the lockstep-equals-
headless test). No rclpy import here.
"""

from __future__ import annotations

NS_PER_S = 1_000_000_000
DEFAULT_PERIOD_NS = 1_000_000  # 1 ms, the paper's 1 kHz


def step_stamp_ns(k: int, period_ns: int = DEFAULT_PERIOD_NS) -> int:
    """Stamp (integer nanoseconds) of step ``k``."""
    return int(k) * int(period_ns)


def stamp_to_seconds(stamp_ns: int) -> float:
    """Seconds of an integer-nanosecond stamp (the only conversion used anywhere)."""
    return stamp_ns / NS_PER_S


def step_time(k: int, period_ns: int = DEFAULT_PERIOD_NS) -> float:
    """Seconds of step ``k``: ``stamp_to_seconds(step_stamp_ns(k))``."""
    return stamp_to_seconds(step_stamp_ns(k, period_ns))


def split_stamp(stamp_ns: int) -> tuple[int, int]:
    """``(sec, nanosec)`` of a stamp, as in ``builtin_interfaces/Time``."""
    return divmod(int(stamp_ns), NS_PER_S)


def join_stamp(sec: int, nanosec: int) -> int:
    """Integer nanoseconds of a ``builtin_interfaces/Time``."""
    return int(sec) * NS_PER_S + int(nanosec)
