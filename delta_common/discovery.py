"""Discovery waits of a node at start-up: peers matched, enough readers. Uses rclpy entities.

Lockstep must not publish step 0 before the peer's reader exists (volatile QoS would drop
it), and a recorder must be matched before the first message of a topic it records (a late
reader gets nothing of what came before). Both waits end early on a stop signal
(:class:`~delta_common.stop.StopRequested`). They poll with
:func:`delta_common.cooperative.pause`, so in a composed process the other loops run meanwhile.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from delta_common.cooperative import pause
from delta_common.ros_params import ParamSpec
from delta_common.stop import STOP

#: The ``recorders`` parameter of the nodes that publish what a recorder records: how many
#: extra readers each output topic must have before its first message.
RECORDERS_PARAM = ParamSpec("recorders", 0, "extra readers (recorders) every output topic "
                            "must have before its first message", range=(0, 10),
                            read_only=True)


def startup_timeout_param(waits_for: str, default_s: float = 120.0) -> ParamSpec:
    """The ``startup_timeout`` parameter: seconds to wait for ``waits_for`` at start."""
    return ParamSpec("startup_timeout", default_s, f"seconds to wait for {waits_for}",
                     range=(0.1, 3600.0), unit="s", read_only=True)


class DiscoveryTimeoutError(TimeoutError):
    """Publishers/subscriptions did not match their peers in time."""


def wait_for_matched(
    publishers: Sequence[Any] = (),
    subscriptions: Sequence[Any] = (),
    *,
    timeout_s: float = 20.0,
    settle_s: float = 0.2,
    poll_s: float = 0.02,
) -> None:
    """Wait until every publisher has a subscriber and every subscription a publisher.

    Lockstep must not publish step 0 before the peer's reader exists (volatile QoS would
    drop it). ``settle_s`` more seconds let the peer match its own endpoints too.
    Raises :class:`DiscoveryTimeoutError` (naming the topics still unmatched) or
    :class:`StopRequested`.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        STOP.check()
        missing = [p.topic_name for p in publishers if p.get_subscription_count() < 1]
        missing += [s.topic_name for s in subscriptions if s.get_publisher_count() < 1]
        if not missing:
            break
        if time.monotonic() > deadline:
            raise DiscoveryTimeoutError(
                f"no peers within {timeout_s:.1f} s on: {', '.join(missing)}"
            )
        pause(poll_s)
    if settle_s > 0:
        pause(settle_s)


def wait_for_subscribers(required: Sequence[tuple[Any, int]], *, timeout_s: float = 60.0,
                         poll_s: float = 0.01) -> None:
    """Wait until each ``(publisher, n)`` has at least ``n`` matched readers.

    Used before the first message of a topic that a recorder must not miss (volatile QoS
    gives a late reader nothing of what came before). Raises :class:`DiscoveryTimeoutError`
    naming the topics short of readers, or :class:`StopRequested`.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        STOP.check()
        short = [f"{p.topic_name} ({p.get_subscription_count()}/{n})" for p, n in required
                 if p is not None and p.get_subscription_count() < n]
        if not short:
            return
        if time.monotonic() > deadline:
            raise DiscoveryTimeoutError(
                f"too few readers within {timeout_s:.1f} s on: {', '.join(short)}")
        pause(poll_s)
