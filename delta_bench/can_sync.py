"""Measure the realtime CAN chain: ``python -m delta_bench.can_sync``.

Starts ``delta_virtual_drives`` as its own process (own process group, always ended), or
with ``--interface virtual`` hosts the simulated drives in this process, runs the bridge
core here in realtime mode on the same python-can bus (``udp_multicast`` by default, on a
private port) with the SYNC source ``--sync-source``, answers every sample with a PD
torque (the controller's place), and prints what the bridge saw: SYNC rate and period
jitter (of the SYNCs it sent, or received from the kernel task / the producing drive),
late cycles (overruns), SYNC -> complete sample latency, incomplete cycles, trips; then
the drives' own SYNC statistics (receiving side). No ROS. The figures are over the last
5000 SYNCs of the run (the bridge keeps that many).

Example::

    .venv/bin/python -m delta_bench.can_sync --duration 10 --sync-source drive
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from can.interfaces.udp_multicast import UdpMulticastBus

from delta_can.bridge import BridgeState, DriveBridge, DriveNotRespondingError, JointFeedback
from delta_can.config import SYNC_SOURCES, BridgeConfig
from delta_can.virtual_drives import VirtualDriveSet
from delta_common.robot_config import load_robot_config


def _stop(proc: subprocess.Popen[bytes], grace_s: float = 3.0) -> int | None:
    """SIGINT, then SIGKILL of the whole process group."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=grace_s)
    return proc.returncode


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def run(duration_s: float, interface: str, channel: str, port: int,
        rpdo_type: int, sync_source: str = "bridge_thread") -> dict[str, object]:
    robot = load_robot_config()
    log = Path(tempfile.mkdtemp(prefix="delta_can_bench_")) / "drives.log"
    options = {"port": port} if interface == "udp_multicast" else {}
    in_process = interface == "virtual"  # python-can's virtual bus exists in one process
    drives: subprocess.Popen[bytes] | None = None
    hosted: VirtualDriveSet | None = None
    if in_process:
        hosted = VirtualDriveSet(robot)
        hosted.connect("virtual", channel)
        hosted.boot()
    else:
        drive_argv = [sys.executable, "-m", "delta_can.virtual_drives", "--interface",
                      interface, "--channel", channel, "--duration", str(duration_s + 30.0)]
        drive_argv += [f"--bus-option=port={port}"] if options else []
        with log.open("wb") as out:
            drives = subprocess.Popen(drive_argv, stdout=out, stderr=subprocess.STDOUT,
                                      start_new_session=True)
    drives_pid = drives.pid if drives is not None else os.getpid()
    # Generous watchdogs: the bench measures the timing, it must not end on a trip.
    bridge = DriveBridge(BridgeConfig.load(
        interface=interface, channel=channel,
        bus_options=[f"{k}={v}" for k, v in options.items()] or [""],
        rpdo_transmission_type=rpdo_type, sync_source=sync_source, tpdo_timeout=1.0,
        command_watchdog=1.0, stall_timeout=5.0, consumer_heartbeat_time=5.0,
        soft_start=False), robot)
    hold: list[np.ndarray] = []

    def answer(feedback: JointFeedback) -> None:
        if not hold:
            hold.append(feedback.position.copy())
        bridge.set_command(3.0 * (hold[0] - feedback.position) - 0.05 * feedback.velocity)

    try:
        bridge.connect()
        deadline = time.monotonic() + 15.0
        while True:
            try:
                bridge.configure()
                break
            except DriveNotRespondingError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.3)
        bridge.add_feedback_callback(answer)
        bridge.start_realtime()
        if not bridge.wait_for_state(BridgeState.RUNNING, 5.0):
            raise RuntimeError(f"bridge not running: {bridge.status()}")
        time.sleep(1.0)  # warm-up
        start = bridge.status()
        cpu0, drives_cpu0, wall0 = time.process_time(), _cpu_seconds(drives_pid), time.monotonic()
        time.sleep(duration_s)
        end = bridge.status()
        wall = time.monotonic() - wall0
        bridge_cpu = (time.process_time() - cpu0) / wall
        drives_cpu = (_cpu_seconds(drives_pid) - drives_cpu0) / wall
        rate, std_us, max_dev_us = bridge.sync_statistics()
        sent = bridge.sync_periods_us()
        dev = np.abs(sent - bridge.config.sync_period_ns / 1e3)
        p50, p99, lat_max = bridge.feedback_latency_us()
        result: dict[str, object] = {
            "interface": interface, "sync_source": sync_source,
            "rpdo_transmission_type": rpdo_type,
            "duration_s": duration_s,
            "sync_rate_hz": round(rate, 1),
            "sync_period_std_us": round(std_us, 1),
            "sync_abs_deviation_p50_us": round(float(np.percentile(dev, 50)), 1),
            "sync_abs_deviation_p99_us": round(float(np.percentile(dev, 99)), 1),
            "sync_abs_deviation_max_us": round(max_dev_us, 1),
            "overruns": end.overruns - start.overruns,
            "cycles": end.cycles - start.cycles,
            "samples": end.feedback_count - start.feedback_count,
            "incomplete_cycles": end.incomplete_cycles - start.incomplete_cycles,
            "sync_to_sample_p50_us": round(p50, 0), "sync_to_sample_p99_us": round(p99, 0),
            "sync_to_sample_max_us": round(lat_max, 0),
            "trips": end.trips, "trip": str(end.trip) if end.trip else "",
            "bridge_process_cpu": round(bridge_cpu, 2),
            "drives_process_cpu": round(drives_cpu, 2),
            "load_average_1min": round(os.getloadavg()[0], 2),
        }
    finally:
        bridge.close()
        if drives is not None:
            _stop(drives)
        if hosted is not None:
            drives_side = hosted.sync_statistics()
            hosted.close()
    if hosted is not None:
        result["drives_process_cpu"] = "(same process)"
        result["drives_side"] = ", ".join(f"{k} {v:.4g}" for k, v in drives_side.items())
        return result
    stats = [line for line in log.read_text().splitlines() if "SYNC total" in line]
    result["drives_side"] = stats[-1].split("]: ", 1)[-1] if stats else "(no statistics)"
    return result


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m delta_bench.can_sync",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0, help="measured seconds")
    parser.add_argument("--interface", default="udp_multicast")
    parser.add_argument("--channel", default="",
                        help="default: the udp_multicast IPv6 group, or a fresh virtual channel")
    parser.add_argument("--port", type=int, default=0, help="udp port (0 = random private)")
    parser.add_argument("--rpdo-type", type=int, default=255)
    parser.add_argument("--sync-source", choices=SYNC_SOURCES, default="bridge_thread",
                        help="who sends SYNC (kernel: python-can send_periodic)")
    args = parser.parse_args(argv)
    port = args.port or random.randint(44000, 44999)
    channel = args.channel or (UdpMulticastBus.DEFAULT_GROUP_IPv6
                               if args.interface == "udp_multicast" else f"bench_{port}")
    result = run(args.duration, args.interface, channel, port, args.rpdo_type,
                 args.sync_source)
    print(json.dumps(result, indent=2))
    return 0 if not result["trips"] else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
