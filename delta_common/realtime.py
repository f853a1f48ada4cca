"""Real-time scheduling of a node's process (SCHED_FIFO), and what is allowed here. No rclpy.

A 1 kHz loop in Python shares the machine's cores with the other nodes of the graph and
with everything else. Under the default policy (SCHED_OTHER) a wake-up of the loop waits
behind the time slices of the others: on the 2-core benchmark machine the plant's period
jitter p99 was 2.7-4.3 ms and the realtime graph missed half its cycles
(docs/benchmarks.md). Under SCHED_FIFO a runnable loop thread preempts every normal thread
at once. This is the lever ``ros2_control``'s ``controller_manager`` uses too (its
``thread_priority`` parameter, default 50).

:func:`set_fifo_priority` moves *every thread* of the calling process to SCHED_FIFO: the
Python thread and the middleware's threads (Fast DDS receive and event threads, which are
on the wake-up path of every message), and threads created later inherit it from their
creator. It needs root, ``CAP_SYS_NICE`` or an ``RLIMIT_RTPRIO`` (``ulimit -r``) at least the
priority. The kernel's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``,
default 95 %) still leaves normal processes a share of every core.

:func:`fifo_permitted` asks the kernel (in a throwaway child process) whether the policy
may be set, so that a runner can choose before it starts any node. A node declares
:data:`REALTIME_PRIORITY_PARAM` and calls :func:`apply_realtime_priority` (a warning, not a
failure, where the kernel refuses).
"""

from __future__ import annotations

import errno
import functools
import os
import resource
import struct
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from delta_common.ros_params import ParamSpec

#: Highest priority a node may ask for (99 is left to the kernel's own threads).
MAX_PRIORITY = 98
#: The runner's default for the loop nodes (ros2_control's controller_manager uses 50 too).
DEFAULT_LOOP_PRIORITY = 50
#: The kernel's PM QoS interface: the CPU wake-up latency every process may ask a bound for.
CPU_DMA_LATENCY = Path("/dev/cpu_dma_latency")


class RealtimeError(OSError):
    """SCHED_FIFO could not be set (no permission, no such policy); the message says why."""


@dataclass(frozen=True)
class FifoResult:
    """What :func:`set_fifo_priority` did: the priority and the threads it moved."""

    priority: int
    threads: int


def _thread_ids() -> list[int]:
    try:
        return sorted(int(name) for name in os.listdir("/proc/self/task"))
    except OSError:  # no /proc: the calling thread only
        return [0]


def set_fifo_priority(priority: int) -> FifoResult:
    """Put every thread of this process under SCHED_FIFO ``priority`` (1 to 98).

    Raises :class:`ValueError` for a priority out of range and :class:`RealtimeError`
    (with the reason and the remedy) when the kernel refuses.
    """
    if not isinstance(priority, int) or not 1 <= priority <= MAX_PRIORITY:
        raise ValueError(f"SCHED_FIFO priority must be an integer in 1..{MAX_PRIORITY}, "
                         f"got {priority!r}")
    if not hasattr(os, "SCHED_FIFO"):
        raise RealtimeError(errno.ENOSYS, "SCHED_FIFO is not available on this system")
    param = os.sched_param(priority)
    moved = 0
    for tid in _thread_ids():
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
        except ProcessLookupError:  # the thread ended meanwhile
            continue
        except PermissionError as exc:
            limit = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
            raise RealtimeError(
                exc.errno, f"SCHED_FIFO priority {priority} not permitted (needs root, "
                f"CAP_SYS_NICE or 'ulimit -r' >= {priority}; it is {limit})") from None
        moved += 1
    return FifoResult(priority, moved)


def current_policy() -> str:
    """``"SCHED_FIFO 50"``, ``"SCHED_OTHER"``, ... for the calling thread."""
    policy = os.sched_getscheduler(0)
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR",
                                         "SCHED_BATCH", "SCHED_IDLE") if hasattr(os, n)}
    name = names.get(policy, str(policy))
    if policy in (getattr(os, "SCHED_FIFO", -1), getattr(os, "SCHED_RR", -1)):
        return f"{name} {os.sched_getparam(0).sched_priority}"
    return name


@functools.cache
def fifo_permitted(priority: int = DEFAULT_LOOP_PRIORITY) -> bool:
    """Whether this process's children may use SCHED_FIFO ``priority`` (asked of the kernel
    in a child process, so the caller's own policy does not change; asked once per
    priority, the answer is kept for the life of the process)."""
    if not hasattr(os, "SCHED_FIFO") or not Path("/proc/self").exists():
        return False
    probe = ("import os; os.sched_setscheduler(0, os.SCHED_FIFO, "
             f"os.sched_param({int(priority)}))")
    try:
        done = subprocess.run([sys.executable, "-c", probe], capture_output=True,
                              timeout=30, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return done.returncode == 0


@contextmanager
def cpu_wakeup_latency(max_us: int = 0, device: Path = CPU_DMA_LATENCY) -> Iterator[bool]:
    """Ask the kernel (PM QoS, ``/dev/cpu_dma_latency``) to keep every CPU out of idle
    states that take longer than ``max_us`` to leave, for as long as the block runs;
    yields whether the request holds (False where the device is missing or not writable).

    With 0 an idle CPU polls instead of halting. On this project's VM (cpuidle driver
    ``haltpoll`` with guest polling off) a halted vCPU must be woken through the
    hypervisor, and every DDS message wakes one; ``cyclictest`` makes the same request by
    default. The price: idle CPUs spin at 100 % while the request holds.
    """
    try:
        fd = os.open(device, os.O_WRONLY)
    except OSError:
        yield False
        return
    try:
        os.write(fd, struct.pack("<i", int(max_us)))
        yield True
    finally:
        os.close(fd)  # the request ends with the last open file descriptor


#: The ``realtime_priority`` parameter of every node with a 1 kHz loop (docs/executor.md).
REALTIME_PRIORITY_PARAM = ParamSpec(
    "realtime_priority", 0, "SCHED_FIFO priority of every thread of the node's process "
    "(0 = normal scheduling); needs root, CAP_SYS_NICE or 'ulimit -r', else a warning and "
    "normal scheduling", range=(0, MAX_PRIORITY), read_only=True)


#: The SCHED_FIFO priority :func:`apply_realtime_priority` gave this process (0: none).
_PROCESS_PRIORITY = {"applied": 0}


def apply_realtime_priority(node: Any, priority: int) -> bool:
    """Move the node's process to SCHED_FIFO ``priority`` (0: leave it); True if it is.

    Refused by the kernel: a warning, and the node goes on under normal scheduling (as
    ``ros2_control``'s ``controller_manager`` does with its ``thread_priority``). Several
    nodes in one process (``delta_compose``): the process runs at the highest priority
    any of them asks for; a lower one does not lower it.
    """
    if priority <= 0:
        return False
    log = node.get_logger()
    if priority <= _PROCESS_PRIORITY["applied"]:
        log.info(f"real-time scheduling: {current_policy()} (process, highest priority of "
                 "its nodes)")
        return True
    try:
        result = set_fifo_priority(int(priority))
    except RealtimeError as exc:
        log.warning(f"{exc.strerror or exc}; running with normal scheduling")
        return False
    _PROCESS_PRIORITY["applied"] = int(priority)
    log.info(f"real-time scheduling: {current_policy()} on {result.threads} threads")
    return True
