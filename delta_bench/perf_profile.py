"""Where the time of the lockstep loop goes: py-spy on every node process of the graph.

Runs the lockstep graph as ``delta_bench``'s ``graph`` section does (every node its own
process, recorder on unless ``--no-recorder``), attaches ``py-spy record --nonblocking -f
raw`` to every node ``--delay`` seconds after the simulator's ``starting`` line for
``--profile-seconds``, and reads each process's threads from ``/proc/<pid>/task`` over the
same window (CPU of the Python thread against Fast DDS's own threads). Prints, per process:
CPU µs per step by thread, and the share of the Python thread's on-CPU samples spent in
each part of the loop (a sample counts for the innermost part of :data:`PARTS` on its
stack), plus the top leaf functions.

    .venv/bin/python -m delta_bench.perf_profile --seconds 20 --profile-seconds 8

py-spy (in .venv) samples only on-CPU stacks (no ``--idle``), so idle waiting is excluded.
``--native`` adds C/C++ frames (py-spy then pauses the process at each sample: slower).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from delta_bench.suite import (
    BENCH_DOMAINS,
    GRAPH_VARIANTS,
    load_average,
    run_lockstep_once,
)
from delta_common.processes import lease_domain_id

PY_SPY = Path(sys.executable).with_name("py-spy")
#: (part name, substring of a py-spy frame "function (file:line)"), innermost match wins.
PARTS: tuple[tuple[str, str], ...] = (
    ("plant step (PyBullet)", "step (delta_sim/plant.py"),
    ("law step", "step (delta_control/laws.py"),
    ("publish", "publish (rclpy/publisher.py"),
    ("take", "take_message"),
    ("take", "take (delta_common/fast_loop.py"),
    ("take", "take_with_info (delta_common/fast_loop.py"),
    ("wait set", "wait (delta_common/fast_loop.py"),
    ("CDR pack/unpack", "delta_common/cdr.py"),
    ("diagnostics", "delta_common/diagnostics.py"),
    ("bag writer", "delta_bag/recorder.py"),
    ("housekeeping executor", "housekeeping (delta_common/fast_loop.py"),
    ("trajectory sample", "delta_traj/trajectory.py"),
    # delta_compose: the hub's one wait set over the parked loops, and the hub itself
    ("composed hub: wait set", "_poll (delta_common/cooperative.py"),
    ("composed hub: scheduling", "run (delta_common/cooperative.py"),
    ("visualiser markers", "delta_viz/"),
)


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds per thread name of ``pid`` (threads of one name summed)."""
    out: dict[str, float] = collections.defaultdict(float)
    tick = os.sysconf("SC_CLK_TCK")
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return {}
    main = str(pid)
    for tid in tids:
        try:
            text = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:
            continue
        name = "python main thread" if tid == main else text[text.index("(") + 1:
                                                                text.rindex(")")]
        fields = text[text.rindex(")") + 2:].split()
        out[name] += (int(fields[11]) + int(fields[12])) / tick
    return dict(out)


def summarize_raw(path: Path) -> dict[str, object]:
    """Shares of the loop parts and the top leaf functions of a py-spy raw file."""
    parts: collections.Counter[str] = collections.Counter()
    leaves: collections.Counter[str] = collections.Counter()
    total = 0
    for line in path.read_text(errors="replace").splitlines():
        stack, _, count_text = line.rpartition(" ")
        if not stack or not count_text.isdigit():
            continue
        count = int(count_text)
        frames = stack.split(";")
        total += count
        leaves[frames[-1]] += count
        part = "other"
        for frame in reversed(frames):
            hit = next((name for name, key in PARTS if key in frame), None)
            if hit:
                part = hit
                break
        parts[part] += count
    return {"samples": total,
            "parts": {k: v / total for k, v in parts.most_common()} if total else {},
            "top_leaves": [(k, v / total) for k, v in leaves.most_common(8)] if total else []}


#: DSO substring -> category of the perf summary (first match wins).
DSO_CATEGORIES: tuple[tuple[str, str], ...] = (
    ("kernel", "kernel"), ("libpython", "Python interpreter"),
    ("libfastrtps", "Fast DDS"), ("libfastcdr", "Fast DDS"), ("librmw", "rmw / rcl"),
    ("librcl", "rmw / rcl"), ("rclpy", "rclpy (pybind11)"), ("pybullet", "PyBullet"),
    ("_multiarray", "NumPy"), ("numpy", "NumPy"), ("libc.so", "libc (malloc, futex)"),
    ("libstdc++", "libstdc++"),
)


def dso_category(dso: str) -> str:
    return next((cat for key, cat in DSO_CATEGORIES if key in dso), "other")


def perf_summary(data: Path, tid_names: dict[str, str]) -> dict[str, object]:
    """CPU shares by process and code category (kernel, interpreter, Fast DDS, ...) and the
    top symbols, from ``perf report``; ``tid_names`` maps thread IDs to node names."""
    def report(sort: str) -> list[tuple[float, list[str]]]:
        text = subprocess.run(["perf", "report", "-i", str(data), "--no-children",
                               "--sort", sort, "--stdio", "-g", "none",
                               "--percent-limit", "0.05"],
                              capture_output=True, text=True, timeout=300).stdout
        rows = []
        for line in text.splitlines():
            parts = line.split()
            if parts and parts[0].endswith("%") and not line.lstrip().startswith("#"):
                rows.append((float(parts[0].rstrip("%")), parts[1:]))
        return rows

    table: dict[str, dict[str, float]] = collections.defaultdict(
        lambda: collections.defaultdict(float))
    for share, cols in report("pid,dso"):
        tid = cols[0].split(":")[0]
        table[tid_names.get(tid, "other")][dso_category(" ".join(cols[1:]))] += share
    symbols = [(" ".join(cols), share) for share, cols in report("dso,sym")[:40]]
    categories = sorted({c for row in table.values() for c in row},
                        key=lambda c: -sum(row.get(c, 0.0) for row in table.values()))
    print("\n## perf (cpu-clock, every thread of the node processes): % of all samples")
    print("| process | " + " | ".join(categories) + " | total |")
    print("|---" * (len(categories) + 2) + "|")
    for proc, row in sorted(table.items(), key=lambda kv: -sum(kv[1].values())):
        print(f"| {proc} | " + " | ".join(f"{row.get(c, 0.0):.1f}" for c in categories)
              + f" | {sum(row.values()):.1f} |")
    print("| all | " + " | ".join(f"{sum(r.get(c, 0.0) for r in table.values()):.1f}"
                                   for c in categories) + " | 100 |")
    print("  top symbols:")
    for sym, share in symbols[:25]:
        print(f"  {share:5.1f} %  {sym}")
    return {"by_process_category": {k: dict(v) for k, v in table.items()},
            "top_symbols": symbols}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="simulated seconds")
    parser.add_argument("--profile-seconds", type=float, default=8.0)
    parser.add_argument("--delay", type=float, default=3.0,
                        help="wall seconds after 'starting' before py-spy attaches")
    parser.add_argument("--rate", type=int, default=500)
    parser.add_argument("--native", action="store_true")
    parser.add_argument("--no-py-spy", action="store_true", help="perf only")
    parser.add_argument("--perf", action="store_true",
                        help="also 'perf record -e cpu-clock' all node processes (DSO shares)")
    parser.add_argument("--no-recorder", action="store_true")
    parser.add_argument("--variant", default="default", choices=sorted(GRAPH_VARIANTS))
    parser.add_argument("--workdir", default=None)
    parser.add_argument("--json", default=None, help="also write the summary here")
    args = parser.parse_args()
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="delta_profile_"))
    spies: list[tuple[str, subprocess.Popen[bytes], Path]] = []
    threads_before: dict[str, dict[str, float]] = {}
    threads_after: dict[str, dict[str, float]] = {}
    window: dict[str, float] = {}
    tids: dict[str, list[str]] = {}

    def attach(pids: dict[str, int]) -> None:
        def start() -> None:
            window["t0"] = time.time()
            for name, pid in pids.items():
                threads_before[name] = thread_cpu(pid)
                try:
                    tids[name] = os.listdir(f"/proc/{pid}/task")
                except OSError:
                    tids[name] = [str(pid)]
                if args.no_py_spy:
                    continue
                out = workdir / f"{name}.raw"
                cmd = [str(PY_SPY), "record", "-r", str(args.rate), "-f", "raw",
                       "-d", str(round(args.profile_seconds)), "-p", str(pid), "-o", str(out)]
                cmd += ["--native"] if args.native else ["--nonblocking"]
                spies.append((name, subprocess.Popen(cmd, stdout=subprocess.DEVNULL,
                                                     stderr=subprocess.PIPE), out))

            if args.perf:
                cmd = ["perf", "record", "-e", "cpu-clock", "-F", "1999", "-g", "-o",
                       str(workdir / "perf.data"), "-p", ",".join(map(str, pids.values())),
                       "--", "sleep", str(args.profile_seconds)]
                spies.append(("perf", subprocess.Popen(cmd, stdout=subprocess.DEVNULL,
                                                       stderr=subprocess.PIPE),
                              workdir / "perf.data"))

            def stop() -> None:
                window["t1"] = time.time()
                for name, pid in pids.items():
                    threads_after[name] = thread_cpu(pid)

            threading.Timer(args.profile_seconds, stop).start()
        threading.Timer(args.delay, start).start()

    load = load_average()
    with lease_domain_id(BENCH_DOMAINS) as domain:
        run = run_lockstep_once(domain, workdir / "run", round(args.seconds * 1000),
                                not args.no_recorder, GRAPH_VARIANTS[args.variant],
                                on_started=attach)
    for name, proc, _ in spies:
        _, err = proc.communicate(timeout=60)
        if proc.returncode != 0:
            print(f"py-spy on {name}: exit {proc.returncode}: {err.decode()[-300:]}",
                  file=sys.stderr)
    print(f"lockstep graph ({'no recorder' if args.no_recorder else 'recorder on'}, "
          f"variant {args.variant}): {run['steady_rtf']:.3f} sim s / wall s, load avg "
          f"{load} -> {load_average()}")
    wall = window.get("t1", 0) - window.get("t0", 0)
    steps_at = [p[0] for p in run["progress"]]
    times_at = [p[1] for p in run["progress"]]
    steps_in_window = float(np.interp(window.get("t1", 0), times_at, steps_at)
                            - np.interp(window.get("t0", 0), times_at, steps_at))
    print(f"profile window {wall:.1f} s, {steps_in_window:.0f} steps "
          f"({steps_in_window / 1000 / wall:.3f} sim s / wall s)")
    summary: dict[str, object] = {"run": run, "window_s": wall, "window_steps":
                                  steps_in_window, "processes": {}}
    tid_names = {tid: name for name, pid in run["pids"].items() for tid in tids.get(name, [])}
    for name, _, raw in spies:
        if name == "perf":
            summary["perf"] = perf_summary(raw, tid_names)
    for name in run["pids"]:
        raw = workdir / f"{name}.raw"
        before, after = threads_before.get(name, {}), threads_after.get(name, {})
        per_thread = {t: (after.get(t, 0.0) - before.get(t, 0.0)) / steps_in_window * 1e6
                      for t in after}
        per_thread = {t: v for t, v in sorted(per_thread.items(), key=lambda kv: -kv[1])
                      if v >= 1.0}
        prof = summarize_raw(raw) if raw.exists() else {"samples": 0, "parts": {},
                                                         "top_leaves": []}
        summary["processes"][name] = {"cpu_us_per_step_by_thread": per_thread, **prof}
        print(f"\n## {name}: CPU us/step by thread: "
              + ", ".join(f"{t} {v:.0f}" for t, v in per_thread.items()))
        print(f"py-spy samples {prof['samples']}; parts of the Python stacks:")
        for part, share in prof["parts"].items():
            print(f"  {share * 100:5.1f} %  {part}")
        print("  top leaf functions:")
        for leaf, share in prof["top_leaves"]:
            print(f"  {share * 100:5.1f} %  {leaf}")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2, default=str))
    print(f"\nraw profiles in {workdir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
