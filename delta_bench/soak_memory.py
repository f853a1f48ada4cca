"""Memory soak of the realtime graph (issue 8, item 8): not a unit test, it takes minutes.

Runs simulator and controller in ``mode:=realtime``, the trajectory node (scenario 1
repeated for the whole run) and, when ``delta_bag.recorder_node`` exists, the recorder,
each its own process in a leased ROS domain with the graph runner's Fast DDS profile
(``config/fastdds_profile.xml``; ``--fastdds-defaults`` to run without), for ``--minutes``
(default 10). Every
``--interval`` seconds it samples the resident memory (``VmRSS`` of /proc/<pid>/status) of
every node process and prints a line. At the end it prints the table, the plant's state
(faults, watchdog trips from the simulator's log) and the recorder's losses (gaps in the
recorded ``/joint_states`` stamps), and checks that every node's RSS stayed within
``--tolerance`` (10 %) of its value after the first ``--baseline`` minute(s).

Exit status 0 if every node stayed within the tolerance (and the recorder lost nothing,
with ``--strict-recorder``), 1 otherwise, 2 for bad arguments.

    .venv/bin/python -m delta_bench.soak_memory --minutes 2
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import re
import sys
import tempfile
import time
from pathlib import Path

import yaml

from delta_common.config import fastdds_profile_env, load_scenarios
from delta_common.processes import ProcessSet, lease_domain_id
from delta_experiment.graph import node_argv
from delta_traj.trajectory import PickAndPlaceTrajectory

SOAK_DOMAINS = range(200, 230)
NODES = ("simulator", "controller", "trajectory", "recorder")


def rss_kib(pid: int) -> int | None:
    """Resident set size of ``pid`` in KiB (None once the process is gone)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    match = re.search(r"^VmRSS:\s+(\d+) kB", text, re.MULTILINE)
    return int(match.group(1)) if match else None


def repeating_scenarios(folder: Path, scenario: str, minutes: float) -> Path:
    """scenarios.yaml with ``scenario`` repeated long enough to keep the robot moving."""
    scenarios = load_scenarios()
    duration = PickAndPlaceTrajectory.from_config(scenarios, scenario).duration
    scenarios["scenarios"][scenario]["cycles"] = math.ceil(minutes * 60.0 / duration) + 1
    path = folder / "scenarios_soak.yaml"
    path.write_text(yaml.safe_dump(scenarios))
    return path


def recorded_gaps(bag: Path) -> tuple[int, int, int]:
    """``(samples, lost, longest gap)`` of ``/joint_states`` in the bag (stamps 1 ms apart)."""
    import numpy as np
    from rosbags.rosbag2 import Reader

    stamps = []
    with Reader(bag) as reader:
        conns = [c for c in reader.connections if c.topic == "/joint_states"]
        for _, _, raw in reader.messages(connections=conns):
            sec = int.from_bytes(raw[4:8], "little", signed=True)
            nanosec = int.from_bytes(raw[8:12], "little")
            stamps.append(sec * 10**9 + nanosec)
    if len(stamps) < 2:
        return len(stamps), 0, 0
    gaps = np.diff(np.sort(np.array(stamps))) // 1_000_000 - 1
    return len(stamps), int(gaps.sum()), int(gaps.max())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="run length (10)")
    parser.add_argument("--interval", type=float, default=5.0, help="seconds between samples")
    parser.add_argument("--baseline", type=float, default=1.0,
                        help="minutes after which the reference RSS is taken (1)")
    parser.add_argument("--tolerance", type=float, default=0.10, help="allowed drift (0.10)")
    parser.add_argument("--scenario", default="scenario1")
    parser.add_argument("--law", default="tdcfos")
    parser.add_argument("--no-recorder", action="store_true")
    parser.add_argument("--strict-recorder", action="store_true",
                        help="also fail if the recorder lost /joint_states samples")
    parser.add_argument("--fastdds-defaults", action="store_true",
                        help="run without config/fastdds_profile.xml (the runner uses it)")
    parser.add_argument("--out", type=Path, default=None, help="folder for logs and the bag")
    args = parser.parse_args(argv)
    if args.minutes <= args.baseline or args.interval <= 0 or not 0 < args.tolerance < 1:
        parser.error("need --minutes > --baseline, --interval > 0, 0 < --tolerance < 1")
    recorder = not args.no_recorder and \
        importlib.util.find_spec("delta_bag.recorder_node") is not None
    out = args.out or Path(tempfile.mkdtemp(prefix="soak_memory_"))
    out.mkdir(parents=True, exist_ok=True)
    scenarios = repeating_scenarios(out, args.scenario, args.minutes)
    bag = out / "bag"
    names = [n for n in NODES if recorder or n != "recorder"]
    samples: list[tuple[float, dict[str, int | None]]] = []
    print(f"soak: {args.minutes:g} min realtime graph ({', '.join(names)}), RSS every "
          f"{args.interval:g} s; logs in {out}", flush=True)
    print("   t [s]  " + "  ".join(f"{n:>10}" for n in names) + "   (RSS, MiB)", flush=True)
    env = {}
    if not args.fastdds_defaults:
        env.update(fastdds_profile_env())
    with lease_domain_id(SOAK_DOMAINS) as domain, \
            ProcessSet(domain, out, extra_env=env) as procs:
        readers = 2
        if recorder:
            procs.start("recorder", node_argv("delta_bag.recorder_node", f"bag_path:={bag}",
                                              f"scenario:={args.scenario}", f"law:={args.law}"))
            readers += 1
        procs.start("controller", node_argv("delta_control.node", "mode:=realtime",
                                            f"law:={args.law}"))
        procs.start("trajectory", node_argv("delta_traj.node", f"scenario:={args.scenario}",
                                            f"scenarios_config:={scenarios}", "lookahead:=20"))
        procs.start("simulator", node_argv("delta_sim.node", "mode:=realtime",
                                           f"expected_subscribers:={readers}",
                                           f"scenarios_config:={scenarios}"))
        pids = {n: procs[n].pid for n in names}
        started = time.monotonic()
        end = started + args.minutes * 60.0
        while time.monotonic() < end:
            crashed = [p.name for p in procs.exited()]
            if crashed:
                print(f"soak: node(s) exited early: {crashed}", flush=True)
                for name in crashed:
                    print(procs[name].read_log()[-2000:])
                return 1
            now = time.monotonic() - started
            row = {n: rss_kib(pid) for n, pid in pids.items()}
            samples.append((now, row))
            print(f"{now:8.0f}  " + "  ".join(
                f"{(row[n] or 0) / 1024:10.1f}" for n in names), flush=True)
            time.sleep(max(0.0, min(args.interval, end - time.monotonic())))
        results = procs.stop_all()
        sim_log = procs["simulator"].read_log()

    failed = False
    baseline_t = args.baseline * 60.0
    print(f"\nRSS relative to the first sample after {args.baseline:g} min "
          f"(tolerance {args.tolerance:.0%}):")
    for name in names:
        series = [(t, row[name]) for t, row in samples if row[name] is not None]
        after = [(t, v) for t, v in series if t >= baseline_t]
        if not after:
            print(f"  {name:>10}: no sample after the baseline")
            failed = True
            continue
        base = after[0][1]
        low, high = min(v for _, v in after), max(v for _, v in after)
        drift = max(high - base, base - low) / base
        ok = drift <= args.tolerance
        failed |= not ok
        print(f"  {name:>10}: start {series[0][1] / 1024:7.1f} MiB, baseline {base / 1024:7.1f}"
              f" MiB, min {low / 1024:7.1f}, max {high / 1024:7.1f}, final "
              f"{after[-1][1] / 1024:7.1f} MiB: drift {drift:+.1%} {'ok' if ok else 'FAIL'}")
    trips = re.findall(r"watchdog: no command", sim_log)
    faults = [line.split("]: ", 1)[-1] for line in sim_log.splitlines() if "plant fault" in line]
    print(f"\nsimulator: {len(trips)} watchdog trips; plant faults: {faults or 'none'}")
    print(f"stopped: {({n: (r.returncode, r.signal_used) for n, r in results.items()})}")
    if recorder:
        n, lost, longest = recorded_gaps(bag)
        print(f"recorder: {n} /joint_states in the bag, {lost} lost (longest gap {longest})")
        if args.strict_recorder and lost:
            failed = True
    print("soak: FAILED" if failed else "soak: ok")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
