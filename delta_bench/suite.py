"""``delta_bench``: benchmark figures of the 1 kHz loop (issue 7), printed and written as JSON.

Sections (``--only`` picks some; all are measured in the same run, in this order):

``headless``
    Plant + controller steps per second, no DDS: the ceiling of this stack.
``controller``
    Law step cost (µs) at GL memory 100, 1,000 and 10,000, and whether it grows no faster
    than linearly (ratio of the cost increments against the ratio of the memory increments).
``graph``
    The lockstep graph, every node its own process as ``delta_experiment`` runs it, with the
    recorder and without: simulated seconds per wall second (steady state, from the
    simulator's ``progress:`` log lines; and start-to-done), its ratio to the headless
    figure, and per-process CPU µs per step (``/proc/<pid>/stat`` utime+stime deltas over
    the same window). Runs are interleaved and repeated (``--graph-repeats``); variants
    (``--graph-variants``) try Fast DDS settings and graph settings (see
    :data:`GRAPH_VARIANTS`), and the composed layouts (``composed``: every node in one
    ``delta_compose`` process; ``composed_recorder_apart``; ``composed_loop_only``).
``realtime``
    The realtime graph (simulator and controller ``mode:=realtime``, trajectory with
    ``lookahead:=20`` as in the realtime fault test, recorder) at 1 kHz for
    ``--realtime-seconds`` (default 60). A listener in this process takes
    ``/joint_states`` and ``/effort_command`` with their DDS sample info: the plant's period
    jitter is the spread of the states' *source timestamps* (the simulator's publish
    instants, so the listener's own scheduling does not enter); the state-to-command latency
    is the command's *reception timestamp* (its arrival, stamped by the DDS receive thread)
    minus the source timestamp of the state with the same stamp (plant time k·h mapped to
    wall time by the instant the simulator published it). Missed cycles and watchdog trips
    come from the simulator's ``/diagnostics`` totals. Window: the whole run.
    ``--realtime-repeats`` runs each variant several times (interleaved) and adds a table of
    medians and ranges; ``composed`` / ``composed_recorder_apart`` run the loop's nodes in
    one ``delta_compose`` process.
``recorder``
    A publisher process sends N JointState topics at 1 kHz for ``--recorder-seconds``; the
    bag is read back with ``rosbags`` and every topic's count compared with what was
    published. Levels ``--recorder-topics`` (messages/s = 1000 N); the recorder's CPU share
    is its CPU seconds per wall second over the publishing window.
``main_job``
    The main job start to done, as the README's quick start runs it (``./run.sh
    experiment``, ``--main-job-repeats`` times, variants ``--main-job-variants``): command to
    exit and command to the tables (when their line reaches this process), the runner's
    graph time (start-up to the last bag), graph episodes per second, the seed statistics'
    time and seeded episodes per second; median and range.
``analysis``
    ``delta_analyze`` on a 60 s bag of the full graph (``test/support/synthetic.py``, plus the
    realtime section's real bag when it ran): wall seconds of the command (start-up
    included) and the analysis time it reports (``--timing``).

Every figure comes with the load average of the machine at the time (the 2-core machine is
shared). JSON: ``--json`` (default ``runs/bench.json``). ``./run.sh bench`` runs this.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import importlib.metadata
import itertools
import json
import math
import os
import platform
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from delta_bag.topics import GRAPH_TOPICS, VISUAL_TOPICS
from delta_bench.fixtures import fixture
from delta_bench.listener import LoopListener
from delta_common.cdr import stamp_ns
from delta_common.config import fastdds_profile_env

#: Domain IDs of the benchmark's graphs (tests and the runner use others).
BENCH_DOMAINS = range(140, 160)
PERIOD_NS = 1_000_000
#: Steps skipped before the steady-state window of a lockstep run (start-up transient).
WARMUP_STEPS = 2000
POLL_S = 0.02


class BenchError(RuntimeError):
    """A benchmark run failed (a node exited, a timeout); the message says which and where."""


# -- machine --------------------------------------------------------------------------------
def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def package_versions() -> dict[str, str]:
    """Versions of the stack (rclpy from its ROS wheel, the rmw and Fast DDS too)."""
    wanted = {
        "rclpy": ("ros-rclpy", "rclpy"), "pybullet": ("pybullet",), "numpy": ("numpy",),
        "rosbags": ("rosbags",), "rmw_fastrtps_cpp": ("ros-rmw-fastrtps-cpp",),
        "fastdds": ("ros-fastrtps",),
    }
    out: dict[str, str] = {}
    for name, dists in wanted.items():
        for dist in dists:
            try:
                out[name] = importlib.metadata.version(dist)
                break
            except importlib.metadata.PackageNotFoundError:
                continue
        else:
            out[name] = "not installed"
    out["rmw_implementation"] = os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    return out


def load_average() -> float:
    """1-minute load average (the 2-core machine is shared: it goes next to each figure)."""
    return round(os.getloadavg()[0], 2)


def proc_cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of process ``pid`` (all threads), None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def all_process_cpu() -> dict[int, float]:
    """CPU seconds of every live process of the machine (precise per-task times; the
    tick-sampled totals of /proc/stat alias with a 1 kHz loop and can come out below the
    benchmarked processes' own times)."""
    out: dict[int, float] = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            cpu = proc_cpu_s(int(entry.name))
            if cpu is not None:
                out[int(entry.name)] = cpu
    return out


def other_cores(first: Mark, last: Mark) -> float:
    """Cores used between two marks by the processes not in the marks' ``cpu_s``: the load
    the shared machine put on the benchmark (the load average also counts the benchmark).
    Processes started in between count from zero; processes gone by ``last`` are missed."""
    wall = last.log_s - first.log_s
    if wall <= 0 or not first.machine or not last.machine:
        return math.nan
    mine = set(first.pids)
    other = sum(cpu - first.machine.get(pid, 0.0) for pid, cpu in last.machine.items()
                if pid not in mine and pid != os.getpid())
    return other / wall


def pct(samples: Sequence[float] | np.ndarray) -> dict[str, float]:
    """p50, p99 and max of ``samples`` (NaN when empty)."""
    a = np.asarray(samples, dtype=float)
    if a.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def _median(values: Sequence[float]) -> float:
    vals = [v for v in values if v == v]
    return statistics.median(vals) if vals else math.nan


def print_table(title: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """A Markdown table on stdout (pasted into docs/benchmarks.md as it is)."""
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return "nan" if v != v else (f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}")
        return str(v)
    print(f"\n{title}\n")
    print("| " + " | ".join(header) + " |")
    print("|" + "|".join("---" for _ in header) + "|")
    for row in rows:
        print("| " + " | ".join(cell(v) for v in row) + " |")
    print(flush=True)


def repeated_runs(label: str, repeats: int, names: Sequence[str],
                  run_once: Callable[[str, int], dict[str, Any]],
                  runs: dict[str, list[dict[str, Any]]], failures: dict[str, list[str]],
                  *, error_tail: int | None = None) -> Iterator[tuple[int, str, dict[str, Any]]]:
    """Each of ``names`` run ``repeats`` times, a round of every name after the other
    (``run_once(name, repeat)``), yielding ``(repeat, name, figures)`` of each run that
    succeeded (also appended to ``runs[name]``). A run that raises :class:`BenchError` is
    counted in ``failures[name]`` and reported as ``<label> <name> run <n>: FAILED: <error>``
    (its last ``error_tail`` characters where given); the other runs go on."""
    for repeat, name in itertools.product(range(repeats), names):
        try:
            fig = run_once(name, repeat)
        except BenchError as exc:  # counted and reported; the other runs go on
            failures.setdefault(name, []).append(str(exc))
            error = str(exc) if error_tail is None else str(exc)[-error_tail:]
            print(f"{label} {name} run {repeat + 1}: FAILED: {error}", flush=True)
            continue
        runs.setdefault(name, []).append(fig)
        yield repeat, name, fig


def _node_argv(module: str, *params: str) -> list[str]:
    from delta_experiment.graph import node_argv

    return node_argv(module, *params)


def fifo_available() -> bool:
    """Whether this user may start processes under SCHED_FIFO (root or CAP_SYS_NICE)."""
    from delta_common.realtime import fifo_permitted

    return fifo_permitted()


def idle_polling(setting: str) -> contextlib.AbstractContextManager[bool]:
    """``auto``: hold a 0 µs CPU wake-up latency request while the block runs (idle CPUs
    poll instead of halting, :func:`delta_common.realtime.cpu_wakeup_latency`, where
    permitted); ``off``: nothing. A lever measured here, not used by the runner: on this
    VM the polling vCPUs drew more hypervisor steal and longer stalls (docs/benchmarks.md).
    """
    if setting == "off":
        return contextlib.nullcontext(False)
    from delta_common.realtime import cpu_wakeup_latency

    return cpu_wakeup_latency(0)


def _priorities(setting: str, mode: str) -> dict[str, str]:
    """``realtime_priority:=N`` per node, as the runner sets them for ``setting``."""
    from delta_experiment.graph import node_priorities

    return {n: f"realtime_priority:={p}" for n, p in node_priorities(setting, mode).items()}


# -- headless and controller ----------------------------------------------------------------
def bench_headless(args: argparse.Namespace, figures: dict[str, Any]) -> dict[str, Any]:
    """Steps per second of the headless loop (PyBullet plant + law), per law."""
    from delta_experiment.headless import run_episode

    out: dict[str, Any] = {}
    for law in ("tdcfos", "tdcios", "tdc"):
        best = 0.0
        load = load_average()
        for _ in range(args.repeats):
            record = run_episode(law, "scenario1", max_steps=args.steps)
            best = max(best, record.steps_per_second)
        out[law] = {"steps_per_second": best, "real_time_factor": best / 1000.0,
                    "load_average": load}
        print(f"headless {law:7s}: {best:8.0f} steps/s ({best / 1000:.1f}x real time), "
              f"load {load}", flush=True)
    return out


def linearity(costs: dict[int, float]) -> dict[str, Any]:
    """Whether ``costs`` (memory -> µs) grows no faster than linearly in the memory.

    Linear cost a + b·N gives increments in the ratio of the memory increments (10 for
    100 -> 1,000 -> 10,000). The verdict allows 50 % timing noise on that ratio; when the
    first increment is below the noise floor (0.5 µs, fixed overhead dominates) it compares
    the costs themselves (c(10,000) <= 10 c(1,000)).
    """
    m = sorted(costs)
    if len(m) != 3:
        raise BenchError(f"linearity needs three memory lengths, got {m}")
    first, second = costs[m[1]] - costs[m[0]], costs[m[2]] - costs[m[1]]
    linear_ratio = (m[2] - m[1]) / (m[1] - m[0])
    ratio = second / first if first > 0 else math.inf
    by_ratio = ratio <= 1.5 * linear_ratio
    by_cost = costs[m[2]] <= (m[2] / m[1]) * costs[m[1]]
    ok = by_ratio if first >= 0.5 else by_cost
    return {"increments_us": [first, second], "increment_ratio": ratio,
            "linear_ratio": linear_ratio, "no_faster_than_linear": bool(ok)}


def bench_controller(args: argparse.Namespace, figures: dict[str, Any]) -> dict[str, Any]:
    """Microseconds per law step against the GL memory length, and the linearity check."""
    from delta_bench.law_step import benchmark_step

    out: dict[str, Any] = {}
    memories = (100, 1000, 10000)
    for law in ("tdcfos", "tdcios", "tdc"):
        # Interleaved rounds, best of each memory: a burst of load on the shared machine
        # then hits one round of every memory rather than all rounds of one.
        costs = dict.fromkeys(memories, math.inf)
        load = load_average()
        for _ in range(args.repeats):
            for memory in memories:
                us = benchmark_step(law, memory, steps=args.controller_steps, repeats=1)
                costs[memory] = min(costs[memory], us)
        for memory in memories:
            out[f"{law}_{memory}"] = {"law": law, "memory": memory,
                                      "us_per_step": costs[memory], "load_average": load}
            print(f"controller {law:7s} memory {memory:6d}: {costs[memory]:6.1f} us/step, "
                  f"load {load}", flush=True)
        lin = linearity(costs)
        out[f"{law}_linearity"] = lin
        first, second = lin["increments_us"]
        ratio = (f"ratio {lin['increment_ratio']:.1f} (linear: {lin['linear_ratio']:.0f})"
                 if first >= 0.5 else "first increment below the 0.5 us noise floor: "
                 f"c(10000)/c(1000) = {costs[10000] / costs[1000]:.2f} (linear: at most 10)")
        print(f"controller {law:7s} increments {first:+.2f} us (100->1000), {second:+.2f} us "
              f"(1000->10000): {ratio}; grows no faster than linearly: "
              f"{'yes' if lin['no_faster_than_linear'] else 'NO'}", flush=True)
    return out


# -- the graph in lockstep ------------------------------------------------------------------
_LOG_LINE = re.compile(r"\[(?P<ts>\d+\.\d+)\] \[(?P<name>[^\]]+)\]: (?P<msg>.*)")
_PROGRESS = re.compile(r"progress: step (\d+)")


class LogTail:
    """New complete lines of a growing log file."""

    def __init__(self, path: Path) -> None:
        self.path, self.offset = path, 0

    def lines(self) -> list[str]:
        try:
            with self.path.open("rb") as stream:
                stream.seek(self.offset)
                chunk = stream.read()
        except FileNotFoundError:
            return []
        end = chunk.rfind(b"\n") + 1
        self.offset += end
        return chunk[:end].decode(errors="replace").splitlines()


@dataclass
class GraphVariant:
    """One configuration of the lockstep graph: environment and extra node parameters."""

    description: str
    env: dict[str, str] = field(default_factory=dict)
    simulator: tuple[str, ...] = ()
    controller: tuple[str, ...] = ()
    trajectory: tuple[str, ...] = ()
    #: config/fastdds_profile.xml (large shared memory) for every node, as the runner does.
    large_shm_profile: bool = True
    #: ``--realtime-priority`` of the runner: ``auto`` (as delta_experiment), ``off``, N.
    priorities: str = "auto"
    #: :func:`idle_polling` setting: ``off`` (as delta_experiment) or ``auto``.
    idle_poll: str = "off"
    #: Extra recorder parameters.
    recorder: tuple[str, ...] = ()
    #: Only the recorder differs from another variant: no run without the recorder.
    recorder_only: bool = False
    #: Node start order (None: the runner's, delta_experiment.graph.START_ORDER).
    start_order: tuple[str, ...] | None = None
    #: Run delta_visualizer (/robot_markers), as delta_experiment does.
    visualizer: bool = True
    #: Nodes run together in one ``delta_compose`` process (the rest one process each).
    composed: tuple[str, ...] = ()


#: Every node of the graph, in the order of ``delta_compose``'s scheduler (critical path first).
ALL_COMPOSED = ("simulator", "controller", "trajectory", "recorder", "visualizer")
#: The process name of the composed nodes.
COMPOSED_PROCESS = "graph"


def compose_argvs(argvs: dict[str, list[str]], kinds: Sequence[str],
                  order: Sequence[str]) -> tuple[dict[str, list[str]], tuple[str, ...]]:
    """The node command lines ``argvs`` (:func:`_node_argv`) with the nodes ``kinds`` merged
    into one ``delta_compose`` process (:data:`COMPOSED_PROCESS`), each parameter given to
    its node (``-p node_name:param:=value``); and the start order with it first."""
    from delta_experiment.graph import NODE_NAMES

    kinds = [k for k in kinds if k in argvs]
    if not kinds:
        return argvs, tuple(order)
    out = {n: a for n, a in argvs.items() if n not in kinds}
    merged = [sys.executable, "-m", "delta_common.compose", *kinds, "--ros-args"]
    for kind in kinds:
        argv = argvs[kind]
        params = argv[argv.index("--ros-args") + 1:] if "--ros-args" in argv else []
        for flag, value in zip(params[::2], params[1::2], strict=True):
            if flag != "-p":
                raise BenchError(f"{kind}: cannot compose the ROS argument {flag} {value}")
            merged += ["-p", f"{NODE_NAMES[kind]}:{value}"]
    out[COMPOSED_PROCESS] = merged
    return out, (COMPOSED_PROCESS, *(n for n in order if n not in kinds))


#: ``default`` is the graph as ``delta_experiment`` starts it (delta_experiment.graph: the
#: large-SHM Fast DDS profile, ``recorders:=1`` with the recorder); the transport variants
#: use Fast DDS's builtin transports instead of the profile.
GRAPH_VARIANTS: dict[str, GraphVariant] = {
    "default": GraphVariant("as delta_experiment runs it (large-SHM Fast DDS profile, "
                            "delta_visualizer)"),
    "no_visualizer": GraphVariant("without delta_visualizer (/robot_markers): the runner "
                                  "before issue 18", visualizer=False),
    "fastdds_defaults": GraphVariant("Fast DDS defaults (no profile)", large_shm_profile=False),
    "shm": GraphVariant("FASTDDS_BUILTIN_TRANSPORTS=SHM", {"FASTDDS_BUILTIN_TRANSPORTS": "SHM"},
                        large_shm_profile=False),
    "udp": GraphVariant("FASTDDS_BUILTIN_TRANSPORTS=UDPv4",
                        {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}, large_shm_profile=False),
    "large_data": GraphVariant("FASTDDS_BUILTIN_TRANSPORTS=LARGE_DATA",
                               {"FASTDDS_BUILTIN_TRANSPORTS": "LARGE_DATA"},
                               large_shm_profile=False),
    "sync": GraphVariant("RMW_FASTRTPS_PUBLICATION_MODE=SYNCHRONOUS",
                         {"RMW_FASTRTPS_PUBLICATION_MODE": "SYNCHRONOUS"}),
    "async": GraphVariant("RMW_FASTRTPS_PUBLICATION_MODE=ASYNCHRONOUS",
                          {"RMW_FASTRTPS_PUBLICATION_MODE": "ASYNCHRONOUS"}),
    "no_clock": GraphVariant("no /clock (publish_clock:=false): 1 delivery fewer per step",
                             simulator=("publish_clock:=false",)),
    "recorder_first": GraphVariant("nodes started recorder, controller, trajectory, "
                                   "simulator (the runner's order before issue 7)",
                                   start_order=("recorder", "controller", "trajectory",
                                                "simulator")),
    "sim_time": GraphVariant("controller and trajectory with use_sim_time:=true (rclpy's "
                             "/clock reader in each): 2 deliveries more per step",
                             controller=("use_sim_time:=true",),
                             trajectory=("use_sim_time:=true",)),
    "normal_scheduling": GraphVariant("no SCHED_FIFO (--realtime-priority off)",
                                      priorities="off"),
    "idle_poll": GraphVariant("idle CPUs poll instead of halting (/dev/cpu_dma_latency = 0)",
                              idle_poll="auto"),
    "wake_recorder": GraphVariant("recorder wakes for each message (poll_period:=0)",
                                  recorder=("poll_period:=0.0",), recorder_only=True),
    "wake_recorder_normal": GraphVariant("wake_recorder under normal scheduling (the runner "
                                         "before issue 7's levers)", priorities="off",
                                         recorder=("poll_period:=0.0",), recorder_only=True),
    "composed": GraphVariant("every node in one delta_compose process, recorder and "
                             "visualiser too (delta_experiment --composed)",
                             composed=ALL_COMPOSED, recorder_only=True),
    "composed_recorder_apart": GraphVariant("simulator, controller, trajectory, visualiser "
                                            "in one delta_compose process, the recorder in "
                                            "its own",
                                            composed=(*ALL_COMPOSED[:3], "visualizer"),
                                            recorder_only=True),
    "composed_no_visualizer": GraphVariant("simulator, controller, trajectory, recorder in "
                                           "one delta_compose process, no visualiser",
                                           composed=ALL_COMPOSED[:4], visualizer=False,
                                           recorder_only=True),
    "composed_loop_only": GraphVariant("simulator, controller, trajectory in one "
                                       "delta_compose process, recorder and visualiser in "
                                       "their own", composed=ALL_COMPOSED[:3],
                                       recorder_only=True),
}


@dataclass
class Mark:
    """A point of a lockstep run: simulator step, its log time, and every process's CPU."""

    step: int
    log_s: float
    cpu_s: dict[str, float | None]
    #: CPU seconds of every process of the machine (:func:`all_process_cpu`).
    machine: dict[int, float] = field(default_factory=dict)
    #: The benchmarked processes' pids (excluded from :func:`other_cores`).
    pids: tuple[int, ...] = ()


@dataclass
class Watch:
    """What :func:`watch_simulator` saw: progress marks and the start and end log times."""

    marks: list[Mark]
    started_s: float = math.nan
    done_s: float = math.nan


def watch_simulator(procs: Any, sim: Any, pids: dict[str, int], timeout_s: float,
                    on_started: Callable[[dict[str, int]], None] | None = None,
                    until_done: bool = False) -> Watch:
    """Follow the simulator's log until it exits (``until_done``: until it logs its
    episode done, for a composed process whose other nodes go on); sample every process's
    CPU at each ``progress:`` line (:class:`BenchError` if another node exits or on
    timeout)."""
    tail = LogTail(sim.log_path)
    watch = Watch([])
    deadline = time.monotonic() + timeout_s
    while True:
        alive = sim.running()
        for line in tail.lines():
            match = _LOG_LINE.search(line)
            if not match or match["name"] != "delta_simulator":
                continue
            msg, log_s = match["msg"], float(match["ts"])
            if ": starting" in msg and msg.startswith(("lockstep", "realtime")):
                watch.started_s = log_s
                if on_started is not None:
                    on_started(pids)
            elif msg.startswith(("lockstep: done", "realtime: done")):
                watch.done_s = log_s
                alive = alive and not until_done
            elif (progress := _PROGRESS.search(msg)) is not None:
                cpu = {n: proc_cpu_s(pid) for n, pid in pids.items()}
                watch.marks.append(Mark(int(progress.group(1)), log_s, cpu,
                                        all_process_cpu(), tuple(pids.values())))
        if not alive:
            return watch
        for proc in procs.exited():
            if proc is not sim:
                raise BenchError(f"{proc.name} exited with status {proc.returncode}; "
                                 f"log: {proc.log_path}")
        if time.monotonic() > deadline:
            raise BenchError(f"simulator did not finish in {timeout_s:.0f} s; log: "
                             f"{sim.log_path}")
        time.sleep(POLL_S)


def cpu_between(first: Mark, last: Mark) -> dict[str, float]:
    """CPU seconds of each process between two marks (NaN for a process gone)."""
    out = {}
    for name, a in first.cpu_s.items():
        b = last.cpu_s.get(name)
        out[name] = math.nan if a is None or b is None else b - a
    return out


def run_lockstep_once(domain: int, out_dir: Path, steps: int, recorder: bool,
                      variant: GraphVariant, on_started: Callable[[dict[str, int]], None]
                      | None = None) -> dict[str, Any]:
    """One lockstep run of the graph; rates, per-process CPU µs per step, load average."""
    from delta_common.processes import ProcessSet

    env = dict(variant.env)
    if variant.large_shm_profile:
        env.update(fastdds_profile_env())
    logs = out_dir / "logs"
    load_before = load_average()
    prio = _priorities(variant.priorities, "lockstep")
    from delta_experiment.graph import START_ORDER, start_in_order

    with idle_polling(variant.idle_poll), ProcessSet(domain, logs, extra_env=env) as procs:
        recorders = (f"recorders:={int(recorder)}",)  # outputs wait for the recorder's readers
        argvs = {
            "controller": _node_argv("delta_control.node", "law:=tdcfos", *recorders,
                                     prio["controller"], *variant.controller),
            "trajectory": _node_argv("delta_traj.node", "scenario:=scenario1", *recorders,
                                     prio["trajectory"], *variant.trajectory),
            "simulator": _node_argv(
                "delta_sim.node", "mode:=lockstep", f"steps:={steps}",
                f"expected_subscribers:={2 + int(recorder) + int(variant.visualizer)}",
                "lockstep_timeout:=30.0", *recorders, prio["simulator"], *variant.simulator),
        }
        if variant.visualizer:  # as in the runner (SCHED_FIFO 1 where permitted)
            argvs["visualizer"] = _node_argv("delta_viz.node", "scenario:=scenario1",
                                             "law:=tdcfos", "reference_source:=scenario",
                                             f"after_readers:={2 + int(recorder)}",
                                             *recorders, prio["visualizer"])
        if recorder:
            argvs["recorder"] = _node_argv(
                "delta_bag.recorder_node", f"bag_path:={out_dir / 'bag'}",
                "scenario:=scenario1", "law:=tdcfos", prio["recorder"], *variant.recorder)
        argvs, order = compose_argvs(argvs, variant.composed,
                                     variant.start_order or START_ORDER)
        composed = "simulator" in variant.composed
        started = start_in_order(procs, argvs, order)
        sim = started[COMPOSED_PROCESS if composed else "simulator"]
        pids = {p.name: p.pid for p in procs}
        watch = watch_simulator(procs, sim, pids, 120.0 + 30.0 * steps / 1000.0, on_started,
                                until_done=composed)
        marks, started_s, done_s = watch.marks, watch.started_s, watch.done_s
        if (composed and done_s != done_s) or (not composed and sim.returncode != 0):
            raise BenchError(f"simulator exited with status {sim.returncode}; log: "
                             f"{sim.log_path}")
        bag_counts: dict[str, int] = {}
        if recorder:
            from delta_experiment.graph import RECORDER_CATCH_UP_S

            time.sleep(RECORDER_CATCH_UP_S)  # as the runner: the recorder takes what is left
            rec = COMPOSED_PROCESS if "recorder" in variant.composed else "recorder"
            result = procs[rec].stop()
            if not result.clean:
                raise BenchError(f"{rec} did not stop cleanly ({result}); log: "
                                 f"{procs[rec].log_path}")
            bag_counts = recorder_counts(procs[rec].read_log())
    window = [m for m in marks if WARMUP_STEPS <= m.step < steps]
    if len(window) < 2:
        raise BenchError(f"lockstep run of {steps} steps too short for a steady window "
                         f"(need > {WARMUP_STEPS + 2000} steps); log: {sim.log_path}")
    first, last = window[0], window[-1]
    n = last.step - first.step
    cpu_us = {name: cpu / n * 1e6 for name, cpu in cpu_between(first, last).items()}
    wall = last.log_s - first.log_s
    total_cpu = sum(v for v in cpu_us.values() if v == v)
    return {
        "steps": steps,
        "steady_rtf": n / 1000.0 / wall,
        "start_to_done_rtf": steps / 1000.0 / (done_s - started_s),
        "window_steps": [first.step, last.step],
        "cpu_us_per_step": cpu_us,
        "cpu_us_per_step_total": total_cpu,
        "cpu_cores_busy": total_cpu * n / 1e6 / wall,
        "other_cores": other_cores(first, last),
        "load_average": [load_before, load_average()],
        "bag": str(out_dir / "bag") if recorder else None,
        "bag_counts": bag_counts,
        # Steps whose sample is missing from the bag, over the 1 kHz data topics (a variant
        # must not look faster by losing data); /clock is keep-last 10 and counted apart.
        "bag_missing": {t: max(0, steps - n) for t, n in bag_counts.items()
                        if t in GRAPH_TOPICS and t != "/diagnostics"
                        and not (t == "/clock" and not n)},
        # The visual topics (delta_viz): one /robot_description, markers at their rate.
        "bag_visual": {t: n for t, n in bag_counts.items() if t in VISUAL_TOPICS}
        if recorder else {},
        "progress": [[m.step, m.log_s] for m in marks],
        "pids": pids,
    }


_CLOSED = re.compile(r"closed .* messages \((?P<counts>[^)]*)\)")


def recorder_counts(log: str) -> dict[str, int]:
    """Messages per topic from the recorder's closing log line (empty if absent)."""
    matches = list(_CLOSED.finditer(log))
    if not matches:
        return {}
    match = matches[-1]
    out = {}
    for item in match["counts"].split(", "):
        topic, _, count = item.rpartition("=")
        if count.isdigit():
            out[topic] = int(count)
    return out


def _headless_ceiling(args: argparse.Namespace, figures: dict[str, Any]) -> float:
    head = figures.get("headless", {}).get("tdcfos")
    if head:
        return float(head["steps_per_second"])
    from delta_experiment.headless import run_episode

    return max(run_episode("tdcfos", "scenario1", max_steps=args.steps).steps_per_second
               for _ in range(args.repeats))


def bench_graph(args: argparse.Namespace, figures: dict[str, Any]) -> dict[str, Any]:
    """Lockstep graph with and without the recorder, per variant, interleaved and repeated."""
    from delta_common.processes import lease_domain_id

    variants = args.graph_variants
    unknown = [v for v in variants if v not in GRAPH_VARIANTS]
    if unknown:
        raise BenchError(f"unknown graph variants {unknown}; known: {sorted(GRAPH_VARIANTS)}")
    if not fifo_available():
        print("graph: SCHED_FIFO is not permitted here: every variant runs under normal "
              "scheduling", flush=True)
    steps = round(args.graph_seconds * 1000)
    headless = _headless_ceiling(args, figures)
    root = Path(args.workdir) / "graph"
    runs: dict[str, list[dict[str, Any]]] = {}
    with lease_domain_id(BENCH_DOMAINS) as domain:
        for repeat in range(args.graph_repeats):
            for name in variants:
                for recorder in (True, False):
                    if not recorder and GRAPH_VARIANTS[name].recorder_only:
                        continue
                    key = f"{name}{'' if recorder else '/no_recorder'}"
                    run = run_lockstep_once(domain, root / f"{name}_{recorder:d}_{repeat}",
                                            steps, recorder, GRAPH_VARIANTS[name])
                    runs.setdefault(key, []).append(run)
                    cpu = ", ".join(f"{k} {v:.0f}" for k, v in run["cpu_us_per_step"].items())
                    print(f"graph {key:22s} run {repeat + 1}: {run['steady_rtf']:.3f} sim s/"
                          f"wall s steady ({run['start_to_done_rtf']:.3f} start to done); "
                          f"CPU us/step {cpu}; load {run['load_average']}, other processes "
                          f"{run['other_cores']:.2f} cores; missing in bag "
                          f"{run['bag_missing']}", flush=True)
    out: dict[str, Any] = {"headless_steps_per_second": headless, "simulated_seconds": steps /
                           1000.0, "variants": {}}
    rows = []
    for key, group in runs.items():
        rtf = [r["steady_rtf"] for r in group]
        names = list(group[0]["cpu_us_per_step"])
        cpu = {n: _median([r["cpu_us_per_step"][n] for r in group]) for n in names}
        summary = {
            "runs": group,
            "steady_rtf_median": _median(rtf), "steady_rtf_best": max(rtf),
            "start_to_done_rtf_median": _median([r["start_to_done_rtf"] for r in group]),
            "ratio_to_headless": _median(rtf) * 1000.0 / headless,
            "cpu_us_per_step_median": cpu,
            "cpu_us_per_step_total_median": _median([r["cpu_us_per_step_total"]
                                                     for r in group]),
            "load_average": [r["load_average"] for r in group],
            "other_cores": [r["other_cores"] for r in group],
            "bag_missing_data_max": max((sum(v for t, v in r["bag_missing"].items()
                                             if t != "/clock") for r in group), default=0),
            "bag_missing_clock_max": max((r["bag_missing"].get("/clock", 0) for r in group),
                                         default=0),
        }
        out["variants"][key] = summary
        rows.append([key, summary["steady_rtf_median"], f"{min(rtf):.3f}-{max(rtf):.3f}",
                     summary["start_to_done_rtf_median"], f"{summary['ratio_to_headless']:.4f}",
                     *(f"{cpu.get(n, math.nan):.0f}" for n in
                       ("simulator", "controller", "trajectory", "recorder", "visualizer")),
                     f"{summary['cpu_us_per_step_total_median']:.0f}",
                     " / ".join(f"{r['load_average'][0]:.1f}" for r in group),
                     " / ".join(f"{r['other_cores']:.2f}" for r in group),
                     f"{summary['bag_missing_data_max']} / {summary['bag_missing_clock_max']}"
                     if key.count("/no_recorder") == 0 else "-"])
    print_table(f"graph (lockstep, {steps / 1000:.0f} s simulated, steady window from step "
                f"{WARMUP_STEPS}; headless {headless:.0f} steps/s)",
                ["variant", "sim s / wall s (median)", "range", "start to done",
                 "ratio to headless", "CPU us/step sim", "ctl", "traj", "rec", "viz",
                 "total",
                 "load avg at start", "other processes [cores]",
                 "missing in bag: data / clock (worst run)"], rows)
    return out


# -- the realtime graph ---------------------------------------------------------------------
class SampleListener(LoopListener):
    """Takes ``/joint_states``, ``/effort_command`` (raw, with DDS sample info) and
    ``/diagnostics`` in a thread of this process, in domain ``domain``.

    Stores, per stamp, the source timestamp (the writer's publish instant) and reception
    timestamp (the DDS receive thread's instant) of each sample, both CLOCK_REALTIME ns.

    The reception timestamp is taken by Fast DDS's receive thread of this process. So that
    this instrument is not the one starved on a loaded machine, its DDS threads are created
    under SCHED_FIFO ``fifo_priority`` (threads inherit the creating thread's policy; the
    calling thread goes back to normal scheduling right after; needs root, else normal;
    :class:`~delta_bench.listener.LoopListener`). ``state_transit_to_listener_us`` in the
    figures checks it: state publish -> reception.
    """

    def __init__(self, domain: int, fifo_priority: int = 60,
                 env: dict[str, str] | None = None) -> None:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        os.environ.pop("ROS_LOCALHOST_ONLY", None)
        self.states: list[tuple[int, int, int]] = []  # (stamp, source ns, received ns)
        self.commands: list[tuple[int, int, int]] = []
        self.diagnostics: dict[str, list[dict[str, str]]] = {}
        saved = {k: os.environ.get(k) for k in (env or {})}
        os.environ.update(env or {})  # read by Fast DDS when the participant is created
        try:
            super().__init__(domain, "delta_bench_listener", priority=fifo_priority,
                             args=["delta_bench"])
        finally:
            for key, value in saved.items():  # later sections' processes: not inherited
                if value is None:
                    os.environ.pop(key, None)
                else:
                    os.environ[key] = value

    def _subscribe(self, loop: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState

        from delta_common import qos

        self.state_sub = loop.create_subscription(JointState, qos.JOINT_STATES,
                                                  qos.data_qos(1000), raw=True)
        self.cmd_sub = loop.create_subscription(JointState, qos.EFFORT_COMMAND,
                                                qos.data_qos(1000), raw=True)
        self.diag_sub = loop.create_subscription(DiagnosticArray, qos.DIAGNOSTICS,
                                                 qos.diagnostics_qos())

    def _take(self, loop: Any) -> None:
        for sub, store in ((self.state_sub, self.states), (self.cmd_sub, self.commands)):
            while (got := loop.take_with_info(sub)) is not None:
                raw, info = got
                store.append((stamp_ns(raw), info["source_timestamp"],
                              info["received_timestamp"]))
        while (got := loop.take_with_info(self.diag_sub)) is not None:
            for status in got[0].status:
                self.diagnostics.setdefault(status.name, []).append(
                    {kv.key: kv.value for kv in status.values})

    def wait_for_publishers(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.state_sub.get_publisher_count() and self.cmd_sub.get_publisher_count():
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        self.stop()
        if self.error is not None:
            raise BenchError(f"listener failed: {type(self.error).__name__}: {self.error}")


def realtime_figures(states: Sequence[tuple[int, int, int]],
                     commands: Sequence[tuple[int, int, int]],
                     period_ns: int = PERIOD_NS) -> dict[str, Any]:
    """Jitter and latency figures from the listener's samples (ROS-free, tested).

    ``states``/``commands``: ``(stamp_ns, source_ns, received_ns)``. Jitter: |Δsource -
    period| between states of consecutive stamps. Latency: command received - state source,
    per stamp present in both; ``late``: latencies over one period.
    """
    by_stamp = {s: src for s, src, _ in states}
    stamps = np.array(sorted(by_stamp), dtype=np.int64)
    src = np.array([by_stamp[s] for s in stamps], dtype=np.int64)
    consecutive = np.diff(stamps) == period_ns
    periods = np.diff(src)[consecutive]
    jitter = np.abs(periods - period_ns)
    answered = {s: rec for s, _, rec in commands}
    latency = np.array([answered[s] - by_stamp[s] for s in by_stamp if s in answered],
                       dtype=np.int64)
    cmd_src = {s: c for s, c, _ in commands}
    publish_lat = np.array([cmd_src[s] - by_stamp[s] for s in by_stamp if s in cmd_src],
                           dtype=np.int64)
    return {
        "states": int(stamps.size), "commands": len(answered),
        "states_without_command": int(sum(1 for s in by_stamp if s not in answered)),
        "period_us": pct(periods / 1e3), "jitter_us": pct(jitter / 1e3),
        "latency_us": pct(latency / 1e3),
        "latency_to_command_publish_us": pct(publish_lat / 1e3),
        "state_transit_to_listener_us": pct(
            np.array([rec - src for _, src, rec in states], dtype=np.int64) / 1e3),
        "latency_over_period": int(np.count_nonzero(latency > period_ns)),
    }


def _diag_number(values: dict[str, str], key: str) -> float:
    try:
        return float(values[key])
    except (KeyError, ValueError):
        return math.nan


#: Realtime variants: the runner's ``--realtime-priority`` setting, the idle-polling
#: setting, whether delta_visualizer (/robot_markers) runs too, and the nodes composed in
#: one ``delta_compose`` process (none: one process each, as started by hand).
REALTIME_VARIANTS: dict[str, tuple[str, str, bool, tuple[str, ...]]] = {
    "plain": ("off", "off", False, ()),    # normal scheduling, CPUs may halt when idle
    "fifo": ("50", "off", False, ()),      # the runner's SCHED_FIFO layout (recorder at 40)
    "fifo_idle_poll": ("50", "auto", False, ()),  # and idle CPUs poll (idle_polling)
    "fifo_markers": ("50", "off", True, ()),  # fifo with the visualiser's markers on
    # simulator, controller, trajectory and recorder in one process (SCHED_FIFO 50)
    "composed": ("50", "off", False, ALL_COMPOSED[:4]),
    # simulator, controller, trajectory in one process; the recorder in its own (40)
    "composed_recorder_apart": ("50", "off", False, ALL_COMPOSED[:3]),
}


def run_realtime_once(domain: int, out_dir: Path, args: argparse.Namespace,
                      variant: tuple[str, str, bool, tuple[str, ...]]) -> dict[str, Any]:
    """One realtime run of the graph with the listener; its figures (see the module doc)."""
    from delta_common.processes import ProcessSet

    steps = round(args.realtime_seconds * 1000)
    recorder = not args.realtime_no_recorder
    env: dict[str, str] = {}
    if not args.realtime_fastdds_defaults:
        env.update(fastdds_profile_env())
    load_before = load_average()
    steal_before = steal_ms()
    from delta_experiment.graph import START_ORDER, start_in_order

    priority, idle_poll, visualizer, composed_kinds = variant
    listener: SampleListener | None = None
    try:
        with idle_polling(idle_poll) as polling, \
                ProcessSet(domain, out_dir / "logs", extra_env=env) as procs:
            prio = _priorities(priority, "realtime")
            # controller, trajectory, this listener, recorder, visualiser
            readers = 3 + int(recorder) + int(visualizer)
            argvs = {
                "controller": _node_argv("delta_control.node", "law:=tdcfos",
                                         "mode:=realtime", prio["controller"]),
                "trajectory": _node_argv("delta_traj.node", "scenario:=scenario1",
                                         f"lookahead:={args.realtime_lookahead}",
                                         prio["trajectory"]),
                "simulator": _node_argv("delta_sim.node", "mode:=realtime",
                                        f"steps:={steps}", f"expected_subscribers:={readers}",
                                        prio["simulator"]),
            }
            if recorder:
                argvs["recorder"] = _node_argv(
                    "delta_bag.recorder_node", f"bag_path:={out_dir / 'bag'}",
                    "scenario:=scenario1", "law:=tdcfos", prio["recorder"])
            if visualizer:
                argvs["visualizer"] = _node_argv("delta_viz.node", "scenario:=scenario1",
                                                 "law:=tdcfos", "reference_source:=scenario",
                                                 f"after_readers:={2 + int(recorder)}",
                                                 prio["visualizer"])
            argvs, order = compose_argvs(argvs, composed_kinds, START_ORDER)
            composed = "simulator" in composed_kinds
            # The runner's order, and the listener last: DDS delivers to the readers in
            # the order they were matched, so the instrument does not delay the loop.
            sim = start_in_order(procs, argvs, order)[
                COMPOSED_PROCESS if composed else "simulator"]
            listener = SampleListener(domain, env=env)
            pids = {p.name: p.pid for p in procs}
            pids["bench listener"] = os.getpid()
            watch = watch_simulator(procs, sim, pids, 120.0 + 3.0 * steps / 1000.0,
                                    until_done=composed)
            if (composed and watch.done_s != watch.done_s) or (
                    not composed and sim.returncode != 0):
                raise BenchError(f"simulator exited with status {sim.returncode}; log: "
                                 f"{sim.log_path}")
            time.sleep(1.5)  # the last commands and diagnostics reach the listener
            if recorder:
                procs[COMPOSED_PROCESS if "recorder" in composed_kinds else "recorder"].stop()
    finally:
        if listener is not None:
            listener.close()
    assert listener is not None
    fig = realtime_figures(listener.states, listener.commands)
    if len(watch.marks) < 2:
        raise BenchError(f"realtime run too short (no two progress lines); log: {sim.log_path}")
    first, last_mark = watch.marks[0], watch.marks[-1]
    cpu_share = {n: c / (last_mark.log_s - first.log_s)
                 for n, c in cpu_between(first, last_mark).items()}
    sim_reports = listener.diagnostics.get("delta_simulator: loop", [])
    ctl_reports = listener.diagnostics.get("delta_controller: loop", [])
    if not sim_reports:
        raise BenchError("no /diagnostics report of the simulator reached the listener")
    last = sim_reports[-1]
    sim_steps = _diag_number(last, "steps")
    missed = _diag_number(last, "missed cycles")
    faulted = "safe state" in sim.read_log()
    fig.update({
        "seconds": args.realtime_seconds, "recorder": recorder, "fifo_priority": priority,
        "visualizer": visualizer, "composed": list(composed_kinds),
        "idle_cpus_poll": polling,
        "large_shm_profile": bool(env),
        "listener_dds_threads_fifo": listener.fifo,
        "trajectory_lookahead": args.realtime_lookahead,
        "simulator_steps_reported": sim_steps,
        "missed_cycles": missed,
        "missed_cycles_per_10000": missed / sim_steps * 1e4 if sim_steps else math.nan,
        "watchdog_trips": _diag_number(last, "watchdog trips"),
        "rejected_commands": _diag_number(last, "rejected messages"),
        "plant_fault": faulted,
        "simulator_jitter_max_us_worst_window": max(
            (_diag_number(r, "jitter max [us]") for r in sim_reports), default=math.nan),
        "controller_take_to_publish_us": {
            "p50_median_window": _median([_diag_number(r, "latency p50 [us]")
                                          for r in ctl_reports]),
            "p99_worst_window": max((_diag_number(r, "latency p99 [us]")
                                     for r in ctl_reports), default=math.nan)},
        "cpu_share": cpu_share,
        "other_cores": other_cores(first, last_mark),
        "load_average": [load_before, load_average()],
        "steal_ms": steal_ms() - steal_before,
        "bag": str(out_dir / "bag") if recorder else None,
    })
    return fig


FLOOR_CHILD = "_floor"


def steal_ms() -> float:
    """Milliseconds the hypervisor kept this VM's vCPUs from running (``/proc/stat``
    steal, all CPUs, since boot); nan where unknown."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def floor_child(argv: Sequence[str]) -> int:
    """Child of the realtime section: a bare 1 kHz timer loop (sleep to each tick, no DDS,
    no work) under SCHED_FIFO ``priority`` for ``seconds``; prints one JSON line with the
    lateness of each wake-up. This is the floor of any 1 kHz loop on this machine."""
    seconds, priority = float(argv[0]), int(argv[1])
    idle_poll = argv[2] if len(argv) > 2 else "off"
    fifo = False
    if priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            fifo = True
        except OSError:
            pass
    n = round(seconds * 1000)
    late = np.empty(n)
    with idle_polling(idle_poll) as polling:
        steal_before = steal_ms()
        tick = time.perf_counter_ns()
        for k in range(n):
            tick += PERIOD_NS
            while (remaining := tick - time.perf_counter_ns()) > 0:
                time.sleep(remaining / 1e9)
            late[k] = (time.perf_counter_ns() - tick) / 1000.0
        steal = steal_ms() - steal_before
    print(json.dumps({
        "fifo": fifo, "idle_cpus_poll": polling, "cycles": n, "steal_ms": steal,
        "late_us": {"p50": float(np.percentile(late, 50)),
                    "p99": float(np.percentile(late, 99)),
                    "p99.9": float(np.percentile(late, 99.9)), "max": float(late.max())},
        "late_over_300us_per_10000": float(np.count_nonzero(late > 300) / n * 1e4),
        "late_over_700us_per_10000": float(np.count_nonzero(late > 700) / n * 1e4),
    }), flush=True)
    return 0


def platform_floor(seconds: float, priority: int, idle_poll: str = "off") -> dict[str, Any]:
    """:func:`floor_child` in a new process; its figures and the load around it."""
    load = load_average()
    done = subprocess.run([sys.executable, "-m", "delta_bench.suite", FLOOR_CHILD,
                           str(seconds), str(priority), idle_poll], capture_output=True,
                          text=True,
                          timeout=seconds * 3 + 60, check=False)
    if done.returncode != 0:
        raise BenchError(f"platform floor probe failed: {done.stderr.strip()[-300:]}")
    fig = json.loads(done.stdout.strip().splitlines()[-1])
    fig["load_average"] = [load, load_average()]
    return fig


def bench_realtime(args: argparse.Namespace, figures: dict[str, Any]) -> dict[str, Any]:
    """The realtime graph at 1 kHz per variant: jitter, latency, missed cycles, trips.

    First the platform's floor: a bare 1 kHz timer loop under SCHED_FIFO (no DDS, no
    work) for ``--realtime-floor-seconds``; no graph can miss fewer cycles than it."""
    from delta_common.processes import lease_domain_id

    unknown = [v for v in args.realtime_variants if v not in REALTIME_VARIANTS]
    if unknown:
        raise BenchError(f"unknown realtime variants {unknown}; known: "
                         f"{sorted(REALTIME_VARIANTS)}")
    out: dict[str, Any] = {"variants": {}}
    for idle_poll in ("off", "auto") if args.realtime_floor_seconds > 0 else ():
        floor = platform_floor(args.realtime_floor_seconds, 50 if fifo_available() else 0,
                               idle_poll)
        out.setdefault("platform_floor", {})[f"idle_poll_{idle_poll}"] = floor
        late = floor["late_us"]
        policy = "SCHED_FIFO 50" if floor["fifo"] else "normal scheduling"
        if floor["idle_cpus_poll"]:
            policy += ", idle CPUs poll"
        print(f"realtime floor (bare 1 kHz timer loop, {policy}, "
              f"{args.realtime_floor_seconds:.0f} s): wake-up late p50 {late['p50']:.0f} / p99 "
              f"{late['p99']:.0f} / p99.9 {late['p99.9']:.0f} / max {late['max']:.0f} us; "
              f"> 300 us: {floor['late_over_300us_per_10000']:.1f}, > 700 us: "
              f"{floor['late_over_700us_per_10000']:.1f} per 10,000; hypervisor steal "
              f"{floor['steal_ms']:.0f} ms", flush=True)
    rows = []
    names = list(args.realtime_variants)
    if not fifo_available() and any(REALTIME_VARIANTS[n][0] != "off" for n in names):
        print("realtime: skipping the SCHED_FIFO variants: not permitted here", flush=True)
        names = [n for n in names if REALTIME_VARIANTS[n][0] == "off"]
    runs: dict[str, list[dict[str, Any]]] = {}
    failures: dict[str, list[str]] = {}
    out["failed_runs"] = failures
    with lease_domain_id(BENCH_DOMAINS) as domain:
        def run_once(name: str, repeat: int) -> dict[str, Any]:
            return run_realtime_once(domain, Path(args.workdir) / f"realtime_{name}_{repeat}",
                                     args, REALTIME_VARIANTS[name])

        for repeat, name, fig in repeated_runs("realtime", args.realtime_repeats, names,
                                               run_once, runs, failures):
            out["variants"][name] = fig if args.realtime_repeats == 1 else {"runs": runs[name]}
            out.setdefault("bag", fig["bag"])
            j, lat = fig["jitter_us"], fig["latency_us"]
            name = f"{name} run {repeat + 1}" if args.realtime_repeats > 1 else name
            print(f"realtime {name}: missed cycles {fig['missed_cycles']:.0f} of "
                  f"{fig['simulator_steps_reported']:.0f} ({fig['missed_cycles_per_10000']:.1f}"
                  f" per 10,000), watchdog trips {fig['watchdog_trips']:.0f}, plant fault "
                  f"{fig['plant_fault']}, latency over 1 ms {fig['latency_over_period']}, "
                  f"states without command {fig['states_without_command']}; state -> "
                  f"command arrival p50 {lat['p50']:.0f} / p99 {lat['p99']:.0f} us; CPU share "
                  + ", ".join(f"{n} {v:.2f}" for n, v in fig["cpu_share"].items())
                  + f"; other processes {fig['other_cores']:.2f} cores", flush=True)
            pub, transit = fig["latency_to_command_publish_us"], fig[
                "state_transit_to_listener_us"]
            rows.append([name, j["p50"], j["p99"], j["max"], lat["p50"], lat["p99"],
                         lat["max"], f"{pub['p50']:.0f} / {pub['p99']:.0f}",
                         f"{transit['p50']:.0f} / {transit['p99']:.0f}",
                         fig["missed_cycles_per_10000"], fig["watchdog_trips"],
                         f"{fig['load_average'][0]} -> {fig['load_average'][1]}",
                         fig["other_cores"], round(fig["steal_ms"])])
    print_table(f"realtime graph, 1 kHz, {args.realtime_seconds:.0f} s per run "
                f"({'without' if args.realtime_no_recorder else 'with'} the recorder)",
                ["variant", "jitter p50 [us]", "p99", "max", "state -> command arrival p50 "
                 "[us]", "p99", "max", "state -> command publish p50 / p99 [us]",
                 "check: state -> listener p50 / p99 [us]", "missed per 10,000",
                 "watchdog trips", "load avg", "other processes [cores]",
                 "hypervisor steal [ms]"], rows)
    if args.realtime_repeats > 1:
        summary = []
        for name, group in runs.items():
            p99 = [r["latency_us"]["p99"] for r in group]
            missed = [r["missed_cycles_per_10000"] for r in group]
            out["variants"][name].update({
                "latency_p99_us_median": _median(p99),
                "latency_p99_us_range": [min(p99), max(p99)],
                "missed_cycles_per_10000_median": _median(missed),
                "missed_cycles_per_10000_range": [min(missed), max(missed)]})
            failed = len(failures.get(name, []))
            summary.append([name, f"{len(group)} ({failed} failed)" if failed else len(group),
                            _median(p99), f"{min(p99):.0f}-{max(p99):.0f}",
                            _median(missed), f"{min(missed):.1f}-{max(missed):.1f}",
                            sum(bool(r["plant_fault"]) for r in group),
                            " / ".join(f"{r['load_average'][0]:.1f}" for r in group)])
        print_table(f"realtime graph, median and range over {args.realtime_repeats} runs of "
                    f"{args.realtime_seconds:.0f} s (window: the whole run; missed cycles "
                    "from the simulator's /diagnostics totals)",
                    ["variant", "runs", "latency p99 [us] (median)", "range",
                     "missed per 10,000 (median)", "range", "runs with a plant fault",
                     "load avg at start"], summary)
    return out


# -- the recorder ---------------------------------------------------------------------------
PUBLISHER_CHILD = "_publish"


def publisher_child(argv: Sequence[str]) -> int:
    """Child process of the recorder section: ``n`` JointState topics at ``rate`` Hz.

    Publishes serialized bytes (no conversion), paced on the wall clock (late steps go out at
    once, so the count is exact), after every publisher has matched a reader. Prints
    ``started`` at step 0 and one JSON line at the end.
    """
    import rclpy
    from sensor_msgs.msg import JointState

    from delta_common import qos
    from delta_common.messages import joint_states_codec

    n, rate, seconds = int(argv[0]), float(argv[1]), float(argv[2])
    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda s, _f: stop.append(s))
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node("delta_bench_publisher")
    pubs = [node.create_publisher(JointState, f"/bench/topic_{i}", qos.data_qos())
            for i in range(n)]
    layout = joint_states_codec().layout
    deadline = time.monotonic() + 30.0
    while not all(p.get_subscription_count() for p in pubs) and time.monotonic() < deadline:
        time.sleep(0.02)
    matched = all(p.get_subscription_count() for p in pubs)
    time.sleep(0.5)
    steps = round(seconds * rate)
    print("started", flush=True)
    start = time.monotonic()
    period = 1.0 / rate
    k = 0
    values = [0.0] * 9
    while matched and k < steps and not stop:
        due = start + k * period
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
        values[0] = float(k)
        raw = layout.pack(values, k * PERIOD_NS)
        for pub in pubs:
            pub.publish(raw)
        k += 1
    elapsed = time.monotonic() - start
    print(json.dumps({"published_per_topic": k, "topics": n, "elapsed_s": elapsed,
                      "matched": matched}), flush=True)
    time.sleep(0.5)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0 if matched else 3


def bag_stamps(bag: Path) -> dict[str, np.ndarray]:
    """Header stamps of every message of every topic, read back with ``rosbags``."""
    from rosbags.rosbag2 import Reader

    out: dict[str, list[int]] = {}
    with Reader(bag) as reader:
        for conn, _t, raw in reader.messages():
            if len(raw) >= 12:
                out.setdefault(conn.topic, []).append(stamp_ns(raw))
    return {t: np.array(v, dtype=np.int64) for t, v in out.items()}


def run_recorder_once(domain: int, out_dir: Path, topics: int, seconds: float,
                      large_shm: bool = False) -> dict[str, Any]:
    """The recorder against ``topics`` JointState topics at 1 kHz; loss and CPU share.

    ``large_shm``: both processes get config/fastdds_profile.xml (16 MB shared
    memory segment), which docs/rosbags.md found to remove loss under overload.
    """
    from delta_common.processes import ProcessSet

    names = [f"/bench/topic_{i}" for i in range(topics)]
    bag = out_dir / "bag"
    env: dict[str, str] = {}
    if large_shm:
        env.update(fastdds_profile_env())
    load_before = load_average()
    with ProcessSet(domain, out_dir / "logs", extra_env=env) as procs:
        rec = procs.start("recorder", _node_argv(
            "delta_bag.recorder_node", f"bag_path:={bag}",
            # Types come from the graph (the recorder polls it): -p topic_types:=[...] is
            # refused by the recorder's parameter declaration (BYTE_ARRAY expected).
            "topics:=[" + ",".join(f"'{t}'" for t in names) + "]"))
        pub = procs.start("publisher", [sys.executable, "-m", "delta_bench.suite",
                                        PUBLISHER_CHILD, str(topics), "1000", str(seconds)])
        tail = LogTail(pub.log_path)
        cpu0 = cpu1 = pcpu0 = pcpu1 = None
        mark0 = mark1 = None
        wall0 = wall1 = math.nan
        report: dict[str, Any] | None = None
        deadline = time.monotonic() + 90.0 + 5.0 * seconds
        while report is None:
            for line in tail.lines():
                if line.startswith("started"):
                    cpu0, wall0 = proc_cpu_s(rec.pid), time.monotonic()
                    pcpu0 = proc_cpu_s(pub.pid)
                    mark0 = Mark(0, wall0, {"rec": cpu0, "pub": pcpu0}, all_process_cpu(),
                                 (rec.pid, pub.pid))
                elif line.startswith("{"):
                    cpu1, wall1 = proc_cpu_s(rec.pid), time.monotonic()
                    pcpu1 = proc_cpu_s(pub.pid)
                    mark1 = Mark(0, wall1, {"rec": cpu1, "pub": pcpu1}, all_process_cpu(),
                                 (rec.pid, pub.pid))
                    report = json.loads(line)
            if report is None:
                if not pub.running() or not rec.running() or time.monotonic() > deadline:
                    raise BenchError(f"recorder benchmark failed (publisher {pub.returncode}, "
                                     f"recorder {rec.returncode}); logs in {out_dir / 'logs'}")
                time.sleep(POLL_S)
        pub.wait(10)
        result = rec.stop()
        if not result.clean:
            raise BenchError(f"recorder did not stop cleanly ({result}); log: {rec.log_path}")
    if not report["matched"]:
        raise BenchError(f"publisher never matched the recorder; log: {pub.log_path}")
    published = int(report["published_per_topic"])
    stamps = bag_stamps(bag)
    lost = {t: published - int(np.unique(stamps.get(t, np.zeros(0))).size) for t in names}
    wall = wall1 - wall0
    return {
        "topics": topics, "profile": "large_shm" if large_shm else "default",
        "published_per_topic": published,
        "offered_msgs_per_s": topics * 1000.0,
        "achieved_msgs_per_s": topics * published / report["elapsed_s"],
        "lost": sum(lost.values()), "lost_per_topic": lost,
        "recorder_cpu_share": (cpu1 - cpu0) / wall if cpu0 is not None and cpu1 is not None
        else math.nan,
        "publisher_cpu_share": (pcpu1 - pcpu0) / wall if None not in (pcpu0, pcpu1)
        else math.nan,
        "load_average": [load_before, load_average()],
        "other_cores": other_cores(mark0, mark1) if mark0 and mark1 else math.nan,
    }


def bench_recorder(args: argparse.Namespace, figures: dict[str, Any]) -> dict[str, Any]:
    """Messages per second the recorder sustains without loss, and its CPU share."""
    from delta_common.processes import lease_domain_id

    levels: list[dict[str, Any]] = []
    profiles = {"default": [False], "large_shm": [True], "both": [False, True]}
    with lease_domain_id(BENCH_DOMAINS) as domain:
        for topics in args.recorder_topics:
            for large_shm in profiles[args.recorder_profile]:  # interleaved
                tag = f"{topics}_{'large_shm' if large_shm else 'default'}"
                run = run_recorder_once(domain, Path(args.workdir) / f"recorder_{tag}",
                                        topics, args.recorder_seconds, large_shm)
                levels.append(run)
                print(f"recorder {topics:3d} topics ({run['profile']:9s}): "
                      f"{run['achieved_msgs_per_s']:8.0f} msg/s, lost {run['lost']}, recorder "
                      f"CPU share {run['recorder_cpu_share']:.2f}, publisher "
                      f"{run['publisher_cpu_share']:.2f}, load {run['load_average']}, other "
                      f"processes {run['other_cores']:.2f} cores", flush=True)
    print_table(f"recorder ({args.recorder_seconds:.0f} s per level, JointState, reliable "
                "keep-last 100)",
                ["topics", "Fast DDS profile", "offered msg/s", "achieved msg/s", "lost",
                 "recorder CPU share", "publisher CPU share", "load avg",
                 "other processes [cores]"],
                [[r["topics"], r["profile"], r["offered_msgs_per_s"], r["achieved_msgs_per_s"],
                  r["lost"], r["recorder_cpu_share"], r["publisher_cpu_share"],
                  f"{r['load_average'][0]} -> {r['load_average'][1]}", r["other_cores"]]
                 for r in levels])
    out: dict[str, Any] = {"levels": levels}
    for profile in ("default", "large_shm"):
        lossless = [r for r in levels if r["lost"] == 0 and r["profile"] == profile]
        if any(r["profile"] == profile for r in levels):
            best = max(lossless, key=lambda r: r["achieved_msgs_per_s"]) if lossless else None
            out[f"max_lossless_msgs_per_s_{profile}"] = (best["achieved_msgs_per_s"] if best
                                                         else 0.0)
            out[f"recorder_cpu_share_at_max_{profile}"] = (best["recorder_cpu_share"] if best
                                                           else math.nan)
    return out


# -- the analysis ---------------------------------------------------------------------------
def time_analyze(bag: Path, out: Path | None, repeats: int) -> dict[str, Any]:
    """Wall seconds of ``delta_analyze BAG`` (a fresh process) and its own ``--timing``."""
    walls, inner = [], []
    argv = [sys.executable, "-m", "delta_bag.analyze", str(bag), "--timing"]
    argv += ["--out", str(out)] if out is not None else []
    load = load_average()
    for _ in range(repeats):
        start = time.perf_counter()
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=600)
        walls.append(time.perf_counter() - start)
        if proc.returncode != 0:
            raise BenchError(f"delta_analyze {bag} failed ({proc.returncode}): "
                             f"{proc.stderr.strip()[-500:]}")
        match = re.search(r"timing: analysis ([\d.]+) s, reports and figures ([\d.]+) s",
                          proc.stderr)
        if match:
            inner.append((float(match.group(1)), float(match.group(2))))
    return {"wall_s_median": _median(walls), "wall_s_best": min(walls), "wall_s": walls,
            "analysis_s_median": _median([a for a, _ in inner]),
            "reports_and_figures_s_median": _median([b for _, b in inner]),
            "load_average": load}


def bench_analysis(args: argparse.Namespace, figures: dict[str, Any]) -> dict[str, Any]:
    """Seconds to analyse a 60 s bag of the full graph with ``delta_analyze``."""
    synthetic = fixture("synthetic")

    root = Path(args.workdir) / "analysis"
    root.mkdir(parents=True, exist_ok=True)
    bag = root / "synthetic_60s"
    if not bag.exists():
        synthetic.write_run_bag(bag, synthetic.make_run(args.analysis_seconds))
    out: dict[str, Any] = {"bag_seconds": args.analysis_seconds, "bags": {}}
    cases = [("synthetic, tables only", bag, None),
             ("synthetic, tables + CSV/JSON + figures", bag, root / "out_synthetic")]
    real = figures.get("realtime", {}).get("bag")
    if real and Path(real).exists():
        cases.append(("realtime graph bag, tables only", Path(real), None))
    rows = []
    for label, path, target in cases:
        fig = time_analyze(path, target, args.repeats)
        fig["bag"] = str(path)
        out["bags"][label] = fig
        rows.append([label, fig["wall_s_median"], fig["wall_s_best"], fig["analysis_s_median"],
                     fig["reports_and_figures_s_median"], fig["load_average"]])
    print_table(f"analysis (delta_analyze on a {args.analysis_seconds:.0f} s bag of the "
                "full graph)",
                ["bag", "wall s (median)", "wall s (best)", "analysis s", "reports+figures s",
                 "load avg"], rows)
    return out


# -- the main job, start to done ------------------------------------------------------------
#: Variants of the main job: the runner's extra arguments. ``default`` is the README's
#: ``./run.sh experiment`` (every default law and scenario, then the seed statistics).
MAIN_JOB_VARIANTS: dict[str, tuple[str, ...]] = {
    "default": (),
    "paper_4": ("--laws", "tdcfos", "tdcios"),  # the paper's 4 (scenario, law) episodes
    "composed": ("--composed",),
    "paper_4_composed": ("--laws", "tdcfos", "tdcios", "--composed"),
}
_MAIN_JOB_FIGURES = {
    "graph_s": re.compile(r"graph done, (?P<n>\d+) episodes \((?P<sim>[\d.]+) s simulated\) "
                          r"in (?P<v>[\d.]+) s wall"),
    "tables_s": re.compile(r"tables (?P<v>[\d.]+) s wall after the command"),
    "statistics_s": re.compile(r"\(\d+ paired resamples\); (?P<v>[\d.]+) s wall\."),
    "seeded_episodes": re.compile(r"seeded episodes: (?P<v>\d+)/\d+ done"),
    "runner_done_s": re.compile(r"delta_experiment: done in (?P<v>[\d.]+) s wall"),
}


def main_job_command() -> list[str]:
    """The main job as the README's quick start runs it: ``./run.sh experiment`` of the
    checkout (its ``.venv`` present), else the installed ``delta_experiment``."""
    run_sh = Path(__file__).resolve().parent.parent / "run.sh"
    if run_sh.is_file():
        return [str(run_sh), "experiment"]
    return [sys.executable, "-m", "delta_experiment.cli"]


def run_main_job_once(out_dir: Path, extra: Sequence[str]) -> dict[str, Any]:
    """One main job, command to exit; the runner's own figures parsed from its output."""
    argv = [*main_job_command(), *extra, "--out", str(out_dir)]
    import resource

    load = load_average()
    cpu_before = resource.getrusage(resource.RUSAGE_CHILDREN)
    begun = time.perf_counter()
    tables_seen = math.nan  # when the tables' last line reached us: what the user sees
    lines: list[str] = []
    with subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True) as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if _MAIN_JOB_FIGURES["tables_s"].search(line):
                tables_seen = time.perf_counter() - begun
        code = proc.wait(timeout=60)
    wall = time.perf_counter() - begun
    stdout = "".join(lines)
    if code != 0:
        raise BenchError(f"{' '.join(argv)} failed ({code}): {stdout.strip()[-500:]}")
    cpu_after = resource.getrusage(resource.RUSAGE_CHILDREN)
    fig: dict[str, Any] = {"command_wall_s": wall, "command_to_tables_s": tables_seen,
                           "load_average": [load, load_average()],
                           # CPU seconds of the job's processes (user + system, those waited
                           # for): against 2 cores x wall, how busy the machine was.
                           "cpu_s": (cpu_after.ru_utime - cpu_before.ru_utime
                                     + cpu_after.ru_stime - cpu_before.ru_stime)}
    for key, pattern in _MAIN_JOB_FIGURES.items():
        found = list(pattern.finditer(stdout))
        fig[key] = float(found[-1]["v"]) if found else math.nan
        if key == "graph_s" and found:
            fig["graph_episodes"] = int(found[-1]["n"])
            fig["graph_simulated_s"] = float(found[-1]["sim"])
    fig["graph_episodes_per_s"] = fig.get("graph_episodes", math.nan) / fig["graph_s"]
    fig["seeded_episodes_per_s"] = fig["seeded_episodes"] / fig["statistics_s"]
    return fig


def bench_main_job(args: argparse.Namespace, figures: dict[str, Any]) -> dict[str, Any]:
    """The main job start to done (``./run.sh experiment``), per variant, repeated."""
    unknown = [v for v in args.main_job_variants if v not in MAIN_JOB_VARIANTS]
    if unknown:
        raise BenchError(f"unknown main job variants {unknown}; known: "
                         f"{sorted(MAIN_JOB_VARIANTS)}")
    runs: dict[str, list[dict[str, Any]]] = {}
    failures: dict[str, list[str]] = {}
    def run_once(name: str, repeat: int) -> dict[str, Any]:
        return run_main_job_once(Path(args.workdir) / f"main_job_{name}_{repeat}",
                                 MAIN_JOB_VARIANTS[name])

    for repeat, name, fig in repeated_runs("main job", args.main_job_repeats,
                                           args.main_job_variants, run_once, runs, failures,
                                           error_tail=300):
        print(f"main job {name} run {repeat + 1}: command to exit {fig['command_wall_s']:.1f} s"
              f", command to tables {fig['command_to_tables_s']:.1f} s, graph "
              f"{fig['graph_s']:.1f} s ({fig.get('graph_episodes', 0)} episodes, "
              f"{fig['graph_episodes_per_s']:.2f}/s), statistics {fig['statistics_s']:.1f} s "
              f"({fig['seeded_episodes_per_s']:.2f} episodes/s); load {fig['load_average']}",
              flush=True)
    out: dict[str, Any] = {"command": " ".join(main_job_command()), "variants": {}}
    rows = []
    keys = ("command_wall_s", "command_to_tables_s", "graph_s", "graph_episodes_per_s",
            "statistics_s", "seeded_episodes_per_s", "cpu_s")
    for name, group in runs.items():
        failed = failures.get(name, [])
        summary: dict[str, Any] = {"runs": group, "extra_args": list(MAIN_JOB_VARIANTS[name]),
                                   "failed_runs": failed}
        row: list[Any] = [name, f"{len(group)} ({len(failed)} failed)" if failed
                          else len(group)]
        for key in keys:
            values = [r[key] for r in group]
            summary[f"{key}_median"] = _median(values)
            summary[f"{key}_range"] = [min(values), max(values)]
            row += [f"{_median(values):.2f} ({min(values):.2f}-{max(values):.2f})"]
        row.append(" / ".join(f"{r['load_average'][0]:.1f}" for r in group))
        out["variants"][name] = summary
        rows.append(row)
    out["failed_runs"] = failures
    print_table(f"main job ({out['command']}), start to done: median (range) over the "
                f"successful runs of {args.main_job_repeats}", ["variant", "runs",
                                                                 "command to exit [s]",
                                                  "command to tables [s]",
                                                  "graph, start-up to last bag [s]",
                                                  "graph episodes/s",
                                                  "statistics [s]", "seeded episodes/s",
                                                  "CPU of the job [s]",
                                                  "load avg at start"], rows)
    return out


SECTIONS: dict[str, Callable[[argparse.Namespace, dict[str, Any]], dict[str, Any]]] = {
    "headless": bench_headless,
    "controller": bench_controller,
    "graph": bench_graph,
    "realtime": bench_realtime,
    "recorder": bench_recorder,
    "analysis": bench_analysis,
    "main_job": bench_main_job,
}


def _finite(value: Any) -> Any:
    """JSON has no NaN/inf: they become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="delta_bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="+", choices=list(SECTIONS), default=None)
    parser.add_argument("--steps", type=int, default=2500, help="steps per headless run")
    parser.add_argument("--repeats", type=int, default=3,
                        help="repeats of headless, controller and analysis timings")
    parser.add_argument("--controller-steps", type=int, default=3000)
    parser.add_argument("--graph-seconds", type=float, default=15.0,
                        help="simulated seconds per lockstep run (>= 5)")
    parser.add_argument("--graph-repeats", type=int, default=2)
    parser.add_argument("--graph-variants", type=lambda s: s.split(","),
                        default=["default", "normal_scheduling"],
                        help="comma-separated, of: " + ", ".join(GRAPH_VARIANTS))
    parser.add_argument("--realtime-seconds", type=float, default=60.0)
    parser.add_argument("--realtime-repeats", type=int, default=1,
                        help="runs of each realtime variant (interleaved)")
    parser.add_argument("--realtime-no-recorder", action="store_true")
    parser.add_argument("--realtime-floor-seconds", type=float, default=30.0,
                        help="seconds of the bare 1 kHz timer loop measured first (0: skip)")
    parser.add_argument("--realtime-variants", type=lambda v: v.split(","),
                        default=list(REALTIME_VARIANTS),
                        help="comma-separated: plain (normal scheduling), fifo (the "
                        "runner's layout: simulator and controller SCHED_FIFO 50, trajectory "
                        "49, recorder 40), fifo_idle_poll (and idle CPUs poll), "
                        "fifo_markers (fifo with delta_visualizer's markers on)")
    parser.add_argument("--realtime-fastdds-defaults", action="store_true",
                        help="realtime nodes without the runner's large-SHM profile")
    parser.add_argument("--realtime-lookahead", type=int, default=20,
                        help="trajectory lookahead (steps) in the realtime run: the realtime "
                        "controller answers a state only once its reference is there")
    parser.add_argument("--recorder-topics", type=int, nargs="+", default=[8, 16, 32],
                        help="levels: topics at 1 kHz each")
    parser.add_argument("--recorder-seconds", type=float, default=10.0)
    parser.add_argument("--recorder-profile", choices=("default", "large_shm", "both"),
                        default="both", help="Fast DDS settings of the recorder runs")
    parser.add_argument("--analysis-seconds", type=float, default=60.0)
    parser.add_argument("--main-job-repeats", type=int, default=5)
    parser.add_argument("--main-job-variants", type=lambda v: v.split(","),
                        default=["default"],
                        help="comma-separated, of: " + ", ".join(MAIN_JOB_VARIANTS))
    parser.add_argument("--workdir", default=None,
                        help="logs and bags of the runs (default: a temporary folder)")
    parser.add_argument("--json", default="runs/bench.json", help="where to write the figures")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == [PUBLISHER_CHILD]:
        return publisher_child(argv[1:])
    if argv[:1] == [FLOOR_CHILD]:
        return floor_child(argv[1:])
    args = build_parser().parse_args(argv)
    if args.graph_seconds * 1000 < WARMUP_STEPS + 3000:
        print(f"delta_bench: --graph-seconds must be >= {(WARMUP_STEPS + 3000) / 1000:g}",
              file=sys.stderr)
        return 2
    temp = None
    if args.workdir is None:
        temp = tempfile.TemporaryDirectory(prefix="delta_bench_")
        args.workdir = temp.name
    figures: dict[str, Any] = {
        "date": dt.datetime.now().isoformat(timespec="seconds"),
        "cpu": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
        "versions": package_versions(), "load_average_at_start": load_average(),
        "command": "delta_bench " + " ".join(argv),
    }
    try:
        for name in args.only or list(SECTIONS):
            try:
                figures[name] = SECTIONS[name](args, figures)
            except BenchError as exc:
                print(f"delta_bench: {name}: {exc}", file=sys.stderr, flush=True)
                figures[name] = {"error": str(exc)}
    finally:
        if temp is not None:
            temp.cleanup()
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_finite(figures), indent=2))
    print(f"figures written to {path}")
    return 1 if any(isinstance(v, dict) and "error" in v for v in figures.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
