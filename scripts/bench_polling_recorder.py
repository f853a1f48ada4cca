"""``delta_recorder`` that polls instead of waking on every message (a benchmark lever).

The recorder's loop (delta_bag.recorder_ros) blocks in ``FastLoop.wait`` and wakes as soon
as any subscription has data: at 1 kHz on 8 topics that is up to ~8000 wake-ups per second
of its Python thread, each re-arming a wait set of 8 subscriptions. This wrapper makes every
``wait`` of the process sleep ``DELTA_RECORDER_POLL_S`` (default 0.01 s) first and then only
check the wait set, so the recorder takes its messages in batches of ~10 per topic. Nothing
else changes (same parameters, same bag). Used by ``delta_bench --graph-variants
polling_recorder`` to measure what the recorder's wake-ups cost the lockstep graph::

    python scripts/bench_polling_recorder.py --ros-args -p bag_path:=/tmp/bag

The subscriptions keep 1000 messages each (``queue_depth``), 1 s at 1 kHz: a 10 ms poll
cannot overflow them.
"""

from __future__ import annotations

import os
import time
from typing import Any

from delta_common import spin

POLL_S = float(os.environ.get("DELTA_RECORDER_POLL_S", "0.01"))
_blocking_wait = spin.FastLoop.wait


def polling_wait(self: Any, timeout_s: float) -> bool:
    """Sleep one poll period (or less, if asked), then look at the wait set without
    blocking; a stop signal still ends the sleep within one period."""
    time.sleep(min(POLL_S, max(timeout_s, 0.0)))
    return _blocking_wait(self, 0.0)


spin.FastLoop.wait = polling_wait  # type: ignore[method-assign]

if __name__ == "__main__":
    from delta_bag.recorder_node import main

    main()
