"""delta_common.realtime (SCHED_FIFO for a node's process) and the runner's priority layout.

The kernel decides, so each test runs in a child process: one where SCHED_FIFO is
permitted (root here, or an rtprio limit) and one where it is refused (as root, a child
without CAP_SYS_NICE through ``setpriv``; otherwise any unprivileged child).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from delta_common.realtime import (
    MAX_PRIORITY,
    cpu_wakeup_latency,
    current_policy,
    fifo_permitted,
    set_fifo_priority,
)
from delta_experiment.graph import NODES, describe_priorities, node_priorities

#: A child that starts two extra threads, moves the process to SCHED_FIFO 7, starts one
#: more thread, and reports every thread's policy (from /proc) as JSON.
CHILD = textwrap.dedent("""
    import json, os, threading, time
    from delta_common.realtime import RealtimeError, set_fifo_priority
    stop = threading.Event()
    early = [threading.Thread(target=stop.wait) for _ in range(2)]
    for t in early: t.start()
    try:
        result = set_fifo_priority(7)
        moved, error = result.threads, None
    except RealtimeError as exc:
        moved, error = 0, str(exc)
    late = threading.Thread(target=stop.wait); late.start()
    time.sleep(0.05)
    policies = {}
    for tid in os.listdir("/proc/self/task"):
        fields = open(f"/proc/self/task/{tid}/stat").read().rsplit(")", 1)[1].split()
        policies[tid] = [int(fields[37]), int(fields[38])]  # rt_priority, policy
    stop.set()
    print(json.dumps({"moved": moved, "error": error, "policies": policies}))
""")


def run_child(prefix: list[str]) -> dict:
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    done = subprocess.run([*prefix, sys.executable, "-c", CHILD], capture_output=True,
                          text=True, timeout=60, env=env, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def refusing_prefix() -> list[str] | None:
    """A command prefix under which SCHED_FIFO is refused (None: none available)."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv"):
        return ["setpriv", "--bounding-set", "-sys_nice", "--inh-caps", "-sys_nice"]
    return None


def test_priority_out_of_range_is_a_value_error():
    for bad in (0, -1, MAX_PRIORITY + 1, 50.0, "50"):
        with pytest.raises(ValueError, match=r"1\.\.98"):
            set_fifo_priority(bad)  # type: ignore[arg-type]


def test_policy_of_this_thread_is_named():
    assert current_policy().startswith("SCHED_")


@pytest.mark.nodes
@pytest.mark.skipif(not fifo_permitted(7), reason="SCHED_FIFO not permitted on this machine")
def test_every_thread_moves_and_new_threads_inherit_it():
    report = run_child([])
    assert report["error"] is None
    assert report["moved"] >= 3  # main thread + the two early threads
    sched_fifo = 1
    assert len(report["policies"]) == 4
    assert all(p == [7, sched_fifo] for p in report["policies"].values()), report


@pytest.mark.nodes
def test_refused_gives_the_reason_and_leaves_normal_scheduling():
    prefix = refusing_prefix()
    if prefix is None:
        pytest.skip("no way to drop CAP_SYS_NICE here (root without setpriv)")
    report = run_child(prefix)
    assert report["moved"] == 0
    assert "not permitted" in report["error"] and "ulimit -r" in report["error"]
    assert all(p == [0, 0] for p in report["policies"].values()), report  # SCHED_OTHER


@pytest.mark.nodes
def test_fifo_permitted_agrees_with_the_kernel():
    prefix = refusing_prefix()
    if prefix is None:
        pytest.skip("no way to drop CAP_SYS_NICE here (root without setpriv)")
    report = run_child([])
    assert fifo_permitted(7) is (report["error"] is None)


def test_node_priorities_layout_per_mode():
    lockstep = node_priorities(50, "lockstep")
    assert lockstep == {"simulator": 50, "controller": 50, "trajectory": 49, "recorder": 51,
                        "visualizer": 1}
    realtime = node_priorities("60", "realtime")
    assert realtime == {"simulator": 60, "controller": 60, "trajectory": 59, "recorder": 50,
                        "visualizer": 1}
    assert node_priorities("off") == dict.fromkeys(NODES, 0)
    assert "normal scheduling" in describe_priorities(node_priorities("off"))
    assert "recorder 51" in describe_priorities(lockstep)
    for bad in ("fast", 10, 98):
        with pytest.raises(ValueError, match="realtime-priority"):
            node_priorities(bad)


@pytest.mark.skipif(shutil.which("chrt") is None, reason="no chrt (util-linux) to ask the "
                    "kernel independently of delta_common.realtime")
@pytest.mark.nodes
def test_auto_priorities_follow_what_the_kernel_permits():
    """``auto`` is ``50`` where the kernel lets a process take SCHED_FIFO 50, else ``off``;
    the kernel is asked here through util-linux's chrt, not through the function that
    node_priorities itself calls."""
    permitted = subprocess.run(["chrt", "-f", "50", "true"], capture_output=True,
                               timeout=30, check=False).returncode == 0
    expected = node_priorities(50) if permitted else dict.fromkeys(NODES, 0)
    assert node_priorities("auto") == expected, permitted


def test_cpu_wakeup_latency_request_is_written_and_held_while_the_block_runs(tmp_path):
    device = tmp_path / "cpu_dma_latency"  # the kernel's device takes the same 4 bytes
    device.write_bytes(b"\xff" * 4)
    with cpu_wakeup_latency(0, device) as held:
        assert held
        assert device.read_bytes() == (0).to_bytes(4, "little")
    with cpu_wakeup_latency(0, tmp_path / "missing") as held:
        assert held is False
