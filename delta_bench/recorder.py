"""Recorder benchmark: 1 kHz traffic on the graph's 7 topics for >= 60 s, bag vs published.

For each mode, starts ``delta_recorder`` and the traffic generator (``test/support/traffic.py``)
as separate processes in their own process groups in one leased ROS domain (50..59),
publishes ``--duration`` seconds of steps (realtime: paced on the wall clock; lockstep:
``/clock`` first, sim time, ``--lockstep-rate`` times real time, 0 = as fast as possible),
stops the recorder with SIGINT and compares, per topic, the count in the bag with the
count published and the step sequence for gaps. Prints the recorder's CPU use, its
resident memory, the time it took to close, and the bag size.

    .venv/bin/python -m delta_bench.recorder                         # 60 s realtime + lockstep
    .venv/bin/python -m delta_bench.recorder --duration 10 --hogs 4 [--profile]
    .venv/bin/python -m delta_bench.recorder --modes realtime --duration 5 --signal-runs 20

``--hogs N`` adds N busy-looping processes (an overloaded machine); ``--profile`` runs the
recorder and the traffic with the large-shared-memory Fast DDS profile of
config/fastdds_profile.xml (default: Fast DDS defaults, as nodes started by hand use).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from delta_bag import topics as graph
from delta_bag.bagio import open_bag
from delta_bench.fixtures import TEST_DIR
from delta_common.cdr import decode_columns
from delta_common.config import fastdds_profile_env
from delta_common.processes import ProcessSet, lease_domain_id

PY = sys.executable
#: The synthetic traffic publisher (a test fixture, run as a script).
TRAFFIC = str(TEST_DIR / "support" / "traffic.py")
TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a live process."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def rss_mb(pid: int) -> float:
    """Resident memory of a live process, MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def steps_of(bag: Path, topic: str) -> np.ndarray:
    with open_bag(bag) as b:
        raw = b.read_raw([topic])[topic]
        if topic == graph.CONTROLLER_STATE:
            return decode_columns(raw.block, raw.msgtype, b.typestore,
                                  ["data"]).numeric["data"][:, 0].astype(np.int64)
        prefix = "clock." if topic == graph.CLOCK else "header.stamp."
        cols = decode_columns(raw.block, raw.msgtype, b.typestore,
                              [prefix + "sec", prefix + "nanosec"])
    return (cols.numeric[prefix + "sec"].astype(np.int64) * 10**9
            + cols.numeric[prefix + "nanosec"]) // 1_000_000


def run_mode(mode: str, args: argparse.Namespace, domain: int, work: Path,
             env: dict[str, str]) -> dict:
    bag = work / f"bench_{mode}"
    rec_argv = [PY, "-m", "delta_bag.recorder_node", "--ros-args", "-p", f"bag_path:={bag}",
                "-p", f"storage:={args.storage}"]
    traffic_argv = [PY, TRAFFIC, "--duration", str(args.duration),
                    "--mode", mode, "--wait-subscribers", "60"]
    if mode == "lockstep":
        rec_argv += ["-p", "use_sim_time:=true"]
        traffic_argv += ["--rate-factor", str(args.lockstep_rate)]
    hogs = [subprocess.Popen([PY, "-c", "while True: pass"], start_new_session=True)
            for _ in range(args.hogs)]
    try:
        with ProcessSet(domain, work / f"logs_{mode}", extra_env=env) as procs:
            rec = procs.start("recorder", rec_argv)
            traffic = procs.start("traffic", traffic_argv)
            if traffic.wait(args.duration * 3 + 120) is None:
                raise SystemExit(f"{mode}: traffic did not finish: {traffic.read_log()[-500:]}")
            cpu = cpu_seconds(rec.pid)
            rss = rss_mb(rec.pid)
            t0 = time.monotonic()
            rec.send_signal(signal.SIGINT)
            code = rec.wait(60)
            close_s = time.monotonic() - t0
            log = traffic.read_log()
            rec_log = rec.read_log()
    finally:
        for hog in hogs:
            os.killpg(hog.pid, signal.SIGKILL)
            hog.wait()
    report = json.loads([ln for ln in log.splitlines() if ln.startswith("{")][-1])
    published = report["published"]
    with open_bag(bag) as b:
        counts = {t: i.count for t, i in b.topics.items()}
    gaps = {}
    for topic in published:
        steps = steps_of(bag, topic)
        expected = np.arange(report["steps"])
        gaps[topic] = int(np.setdiff1d(expected, steps).size)
    size = sum(p.stat().st_size for p in bag.iterdir())
    return {
        "mode": mode, "exit": code, "elapsed_s": report["elapsed_s"],
        "steps": report["steps"], "late_max_s": report["late_max_s"],
        "published": published, "in_bag": {t: counts.get(t, 0) for t in published},
        "missing": gaps, "cpu_s": cpu, "cpu_pct": 100 * cpu / max(report["elapsed_s"], 1e-9),
        "rss_mb": rss, "close_s": close_s, "bag_mb": size / 1e6,
        "burst": [ln for ln in rec_log.splitlines() if "largest burst" in ln][-1:],
    }


def signal_runs(n: int, domain: int, work: Path, env: dict[str, str]) -> bool:
    """Issue 8, item 4: SIGINT/SIGTERM at ``n`` random moments of 1 kHz traffic; every
    bag must open and hold a gap-free run of steps on every topic."""
    import random

    rng = random.Random(8)
    ok = True
    with ProcessSet(domain, work / "logs_signals", extra_env=env) as procs:
        traffic = procs.start("traffic", [PY, TRAFFIC, "--duration",
                                          str(10 + 7 * n), "--wait-subscribers", "60"])
        for i in range(n):
            bag = work / f"signal_{i}"
            rec = procs.start(f"rec{i}", [PY, "-m", "delta_bag.recorder_node", "--ros-args",
                                          "-p", f"bag_path:={bag}"])
            delay = rng.uniform(0.0, 5.0)
            time.sleep(delay)
            sig = signal.SIGINT if i % 2 else signal.SIGTERM
            rec.send_signal(sig)
            code = rec.wait(30)
            verdict = "no bag (stopped during start-up)"
            if bag.exists():
                try:
                    with open_bag(bag) as b:
                        counts = {t: inf.count for t, inf in b.topics.items()}
                    gaps = 0
                    for topic in (graph.JOINT_STATES, graph.REFERENCE, graph.CLOCK):
                        if counts.get(topic):
                            s = steps_of(bag, topic)
                            gaps += int(s[-1] - s[0] + 1 - s.size)
                    verdict = (f"{sum(counts.values())} messages, {gaps} gaps"
                               if gaps == 0 else f"GAPS: {gaps}")
                    ok &= gaps == 0 and code == 0
                except Exception as exc:  # report, do not stop the series
                    verdict = f"UNREADABLE: {exc}"
                    ok = False
            print(f"  stop {i + 1:2d}: {signal.Signals(sig).name} after {delay:.2f} s, "
                  f"exit {code}: {verdict}")
        traffic.send_signal(signal.SIGINT)
    return ok


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--modes", nargs="+", default=["realtime", "lockstep"],
                        choices=["realtime", "lockstep"])
    parser.add_argument("--lockstep-rate", type=float, default=1.0,
                        help="lockstep speed, times real time (0 = as fast as possible)")
    parser.add_argument("--storage", default="mcap", choices=["mcap", "sqlite3"])
    parser.add_argument("--hogs", type=int, default=0, help="busy-looping extra processes")
    parser.add_argument("--profile", action="store_true",
                        help="use the large-shared-memory Fast DDS profile")
    parser.add_argument("--keep", action="store_true", help="keep the bags")
    parser.add_argument("--signal-runs", type=int, default=0, metavar="N",
                        help="then stop N recorders with SIGINT/SIGTERM at random moments")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_recorder_"))
    env = {}
    if args.profile:
        env.update(fastdds_profile_env())
    print(f"bench_recorder: {args.duration:g} s per mode, storage {args.storage}, "
          f"{args.hogs} CPU hogs, Fast DDS profile {'on' if args.profile else 'off'}, "
          f"{os.cpu_count()} cores; bags in {work}")
    failed = False
    with lease_domain_id(range(50, 60)) as domain:
        for mode in args.modes:
            r = run_mode(mode, args, domain, work, env)
            lost = sum(r["published"][t] - r["in_bag"][t] for t in r["published"])
            total = sum(r["published"].values())
            failed |= lost != 0 or r["exit"] != 0
            print(f"\n{mode}: {r['steps']} steps in {r['elapsed_s']:.1f} s "
                  f"(publisher late by up to {r['late_max_s'] * 1e3:.0f} ms), "
                  f"{total} messages published, {lost} lost")
            for t in r["published"]:
                print(f"  {t:20s} published {r['published'][t]:7d}  in bag {r['in_bag'][t]:7d}"
                      f"  missing steps {r['missing'][t]}")
            print(f"  recorder: {r['cpu_s']:.1f} s CPU ({r['cpu_pct']:.0f} % of one core), "
                  f"{r['rss_mb']:.0f} MB resident, closed in {r['close_s']:.2f} s "
                  f"(exit {r['exit']}); bag {r['bag_mb']:.1f} MB; {' '.join(r['burst'])}")
        if args.signal_runs:
            print(f"\n{args.signal_runs} recorders stopped at random moments of 1 kHz traffic:")
            failed |= not signal_runs(args.signal_runs, domain, work, env)
    if not args.keep:
        subprocess.run(["rm", "-rf", str(work)], check=False)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
