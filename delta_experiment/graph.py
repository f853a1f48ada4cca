"""The experiment over the ROS 2 graph: every node its own process, lockstep, one bag a run.

For each (scenario, law) the runner starts, in one leased ROS domain with discovery kept
on this host: the recorder (bag ``<run>/bags/<scenario>_<law>``), the controller, the
trajectory node and the simulator (``steps`` = path duration + settling). The simulator
waits for its readers, runs the steps and exits; the runner then stops the recorder
(SIGINT: the bag is closed cleanly) and the other nodes (SIGINT, SIGTERM, then SIGKILL of
the process group). Progress comes from the simulator's log. At the end ``delta_analyze``
reads the bags and the runner prints Tables 3/4 from them.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from delta_bag.fastdds import ENV_VAR as FASTDDS_PROFILE_ENV
from delta_bag.fastdds import write_profile
from delta_common.config import load_scenarios
from delta_common.processes import ProcessSet, lease_domain_id
from delta_common.realtime import DEFAULT_LOOP_PRIORITY, MAX_PRIORITY, fifo_permitted
from delta_common.robot_config import RobotConfig, load_robot_config
from delta_experiment.variants import variant
from delta_traj.trajectory import PickAndPlaceTrajectory

#: Domain IDs the runner leases from (tests use 40-99).
RUNNER_DOMAINS = range(100, 200)
STARTUP_BUDGET_S = 120.0
#: Wall seconds allowed per simulated second before a run counts as hung.
WALL_PER_SIM_S = 30.0
#: Seconds the recorder gets after the last step before it is stopped.
RECORDER_CATCH_UP_S = 1.5
#: The graph's nodes.
NODES = ("recorder", "controller", "trajectory", "simulator", "visualizer")
#: Start order: the critical path first, the others ``START_STAGGER_S`` later. A Fast DDS
#: writer delivers to its readers one by one, in the order they were matched, ~35 µs of
#: publisher CPU each (docs/benchmarks.md): started first, the controller's /joint_states
#: reader and the simulator's /effort_command reader come first in those lists, and the
#: recorder's last. The recorder misses nothing: the nodes' outputs wait for its readers
#: (``recorders:=1``) and the simulator waits for every /joint_states reader.
#: The visualiser (off the critical path, docs/visualization.md) starts with the first two,
#: so that its start-up runs during the stagger (started with the others, it was the last
#: node ready and held step 0 back by about a second per run on a busy machine); it
#: subscribes only once the three other /joint_states readers exist (``after_readers``),
#: so its reader is still the last one served.
START_ORDER = ("controller", "simulator", "visualizer", "trajectory", "recorder")
START_STAGGER_S = 1.0
#: Nodes started before the stagger when they lead ``order`` (at least the first two are).
FIRST_BATCH = frozenset({"controller", "simulator", "visualizer"})


def start_in_order(procs: ProcessSet, argvs: dict[str, list[str]],
                   order: tuple[str, ...] = START_ORDER,
                   stagger_s: float = START_STAGGER_S) -> dict[str, object]:
    """Start the nodes of ``argvs`` in ``order``: the leading ones of :data:`FIRST_BATCH`
    (at least two), then ``stagger_s`` later the rest; the started processes by name."""
    names = [n for n in order if n in argvs]
    head = 0
    while head < len(names) and names[head] in FIRST_BATCH:
        head += 1
    head = max(head, 2)
    started: dict[str, object] = {}
    for i, name in enumerate(names):
        if i == head and stagger_s > 0:
            time.sleep(stagger_s)
        started[name] = procs.start(name, argvs[name])
    return started


def node_priorities(setting: str | int, mode: str = "lockstep") -> dict[str, int]:
    """SCHED_FIFO priority of each node (0: normal scheduling) for ``--realtime-priority``.

    ``"off"``: none. ``N``: the simulator and the controller (the critical path) at N, the
    trajectory (it publishes ahead, off that path) at N-1. The recorder: in ``lockstep``
    at N+1, above the loop: the loop runs as fast as the cores allow and would starve a
    recorder below it (its bag then lost whole blocks); the recorder sleeps 10 ms between
    takes, so it preempts the loop only briefly. In ``realtime`` at N-10: the 1 kHz loop
    leaves it CPU enough, and must not wait for it. ``"auto"``: N = 50 if the kernel
    permits it here, else ``"off"`` (docs/executor.md).
    """
    if setting == "off":
        return dict.fromkeys(NODES, 0)
    if setting == "auto":
        if not fifo_permitted(DEFAULT_LOOP_PRIORITY):
            return dict.fromkeys(NODES, 0)
        setting = DEFAULT_LOOP_PRIORITY
    try:
        top = int(setting)
    except ValueError:
        raise ValueError(f"--realtime-priority: 'auto', 'off' or an integer, not "
                         f"{setting!r}") from None
    if not 11 <= top <= MAX_PRIORITY - 1:
        raise ValueError(f"--realtime-priority {top}: must be in 11..{MAX_PRIORITY - 1}")
    recorder = top + 1 if mode == "lockstep" else top - 10
    # The visualiser always runs under normal scheduling: it must never take a core from
    # the loop (it falls behind instead; its queues hold 10 s).
    return {"simulator": top, "controller": top, "trajectory": top - 1,
            "recorder": recorder, "visualizer": 0}


def describe_priorities(priorities: dict[str, int]) -> str:
    """One line for the runner's log: who runs under SCHED_FIFO."""
    if not any(priorities.values()):
        return "normal scheduling (SCHED_FIFO off or not permitted here)"
    return "SCHED_FIFO " + ", ".join(f"{n} {p}" if p else f"{n} normal"
                                     for n, p in priorities.items())


class GraphRunError(RuntimeError):
    """A node of the graph failed (exit status, timeout); the message names it."""


@dataclass
class RunSpec:
    scenario: str
    law: str  # law label of delta_experiment.variants (tdcfos, tdcios, tdcios_rv, ...)
    steps: int
    bag: Path
    logs: Path


def node_argv(module: str, *params: str) -> list[str]:
    """``python -m delta_common.node_main module --ros-args -p a:=b ...``: the node of
    ``module`` with the stop state installed before rclpy is imported (works installed or
    from a checkout)."""
    argv = [sys.executable, "-m", "delta_common.node_main", module]
    if params:
        argv.append("--ros-args")
        for param in params:
            argv += ["-p", param]
    return argv


def steps_for(scenario: str, settle_s: float, max_steps: int | None,
              robot: RobotConfig | None = None) -> int:
    robot, scenarios = robot or load_robot_config(), load_scenarios()
    duration = PickAndPlaceTrajectory.from_config(scenarios, scenario).duration
    steps = round((duration + settle_s) / robot.sampling_period)
    return min(steps, max_steps) if max_steps else steps


class ProgressTail:
    """Prints the simulator's ``progress:`` log lines as they appear."""

    def __init__(self, path: Path, prefix: str) -> None:
        self.path, self.prefix, self.offset = path, prefix, 0

    def poll(self) -> None:
        try:
            with self.path.open("rb") as stream:
                stream.seek(self.offset)
                chunk = stream.read()
        except FileNotFoundError:
            return
        end = chunk.rfind(b"\n") + 1
        self.offset += end
        for line in chunk[:end].decode(errors="replace").splitlines():
            if "progress:" in line:
                print(f"{self.prefix} {line.split('progress:', 1)[1].strip()}", flush=True)


def run_one(domain: int, spec: RunSpec, prefix: str, extra_params: list[str],
            env: dict[str, str] | None = None,
            priorities: dict[str, int] | None = None, visualizer: bool = True,
            robot_config: str = "") -> float:
    """Run one (scenario, law) over the graph; the wall seconds of the stepping.

    ``visualizer``: also run ``delta_visualizer`` (``/robot_markers`` and
    ``/robot_description`` in the bag, docs/visualization.md). ``robot_config`` (a robot
    YAML file, '' = the shipped one) goes to the simulator, the trajectory node and the
    visualizer, and its drive limit to the controller's ``torque_limit``.
    """
    prio = {n: f"realtime_priority:={(priorities or {}).get(n, 0)}" for n in NODES}
    robot = [f"robot_config:={Path(robot_config).resolve()}"] if robot_config else []
    # The controller knows no robot file: its torque_limit (docs/control.md) follows the
    # drive of the robot the simulator runs, as run_episode does headless.
    limit = load_robot_config(robot_config).drive_torque_limit if robot_config else None
    torque_limit = [f"torque_limit:=[{limit!r}, {limit!r}, {limit!r}]"] if limit else []
    argvs: dict[str, list[str]] = {}
    if visualizer:
        # The reference from the scenario, not /reference: one delivery per step fewer
        # for the trajectory node (docs/visualization.md).
        argvs["visualizer"] = node_argv(
            "delta_viz.node", f"scenario:={spec.scenario}", f"law:={spec.law}",
            "reference_source:=scenario", "recorders:=1", "after_readers:=3", *robot)
    with ProcessSet(domain, spec.logs, extra_env=env) as procs:
        # No use_sim_time for controller and trajectory: their time is the stamps of the
        # messages they take, and rclpy's /clock reader would cost the simulator two
        # deliveries per step (docs/benchmarks.md, variant sim_time). /clock is still
        # published and recorded.
        started = start_in_order(procs, {**argvs,
            "recorder": node_argv(
                "delta_bag.recorder_node", f"bag_path:={spec.bag}",
                f"scenario:={spec.scenario}", f"law:={spec.law}", prio["recorder"]),
            "controller": node_argv(
                "delta_control.node", *variant(spec.law).ros_parameters(), "recorders:=1",
                prio["controller"], *torque_limit, *extra_params),
            "trajectory": node_argv(
                "delta_traj.node", f"scenario:={spec.scenario}", "recorders:=1",
                prio["trajectory"], *robot),
            "simulator": node_argv(
                "delta_sim.node", "mode:=lockstep", f"steps:={spec.steps}",
                f"expected_subscribers:={3 + len(argvs)}", "recorders:=1",
                "lockstep_timeout:=30.0",
                prio["simulator"], *robot),
        })
        sim = started["simulator"]
        tail = ProgressTail(spec.logs / "simulator.log", prefix)
        started = time.monotonic()
        deadline = started + STARTUP_BUDGET_S + WALL_PER_SIM_S * spec.steps / 1000.0
        while sim.running():
            time.sleep(0.25)
            tail.poll()
            for proc in procs.exited():
                if proc is not sim:
                    raise GraphRunError(f"{proc.name} exited with status {proc.returncode} "
                                        f"during {spec.scenario}/{spec.law}; log: "
                                        f"{proc.log_path}")
            if time.monotonic() > deadline:
                raise GraphRunError(f"simulator did not finish {spec.steps} steps in time; "
                                    f"log: {sim.log_path}")
        tail.poll()
        wall = time.monotonic() - started
        if sim.returncode != 0:
            raise GraphRunError(f"simulator exited with status {sim.returncode}; log: "
                                f"{sim.log_path}")
        # Let the recorder take what DDS still holds for it (it may lag the lockstep loop by
        # some milliseconds on a busy machine), then stop it first, so that the bag is
        # closed while its publishers still exist.
        time.sleep(RECORDER_CATCH_UP_S)
        result = procs["recorder"].stop()
        if not result.clean:
            raise GraphRunError(f"recorder did not stop cleanly ({result}); log: "
                                f"{procs['recorder'].log_path}")
    return wall


def run_graph(args: argparse.Namespace) -> int:
    """``delta_experiment`` (default mode): the paper's experiment over the graph."""
    from delta_experiment.results import new_run_dir

    try:
        priorities = node_priorities(args.realtime_priority)
    except ValueError as exc:
        print(f"delta_experiment: {exc}", file=sys.stderr, flush=True)
        return 2
    run_dir = args.run_dir = new_run_dir(args.out, "graph")
    # Larger Fast DDS shared-memory buffers for every node (docs/rosbags.md, "Loss under
    # overload"): without them a starved reader can lose a block of 1 kHz messages.
    profile = write_profile(run_dir / "fastdds_profile.xml")
    env = {FASTDDS_PROFILE_ENV: str(profile.resolve())}
    pairs = [(s, law) for s in args.scenarios for law in args.laws]
    bags: list[Path] = []
    print(f"delta_experiment: {len(pairs)} runs over the ROS 2 graph (lockstep), "
          f"output in {run_dir}", flush=True)
    print(f"delta_experiment: {describe_priorities(priorities)}", flush=True)
    try:
        with lease_domain_id(RUNNER_DOMAINS) as domain:
            print(f"delta_experiment: ROS domain {domain}, discovery on localhost only",
                  flush=True)
            for i, (scenario, law) in enumerate(pairs, 1):
                steps = steps_for(scenario, args.settle, args.max_steps,
                                  getattr(args, "robot", None))
                name = f"{scenario}_{law}"
                spec = RunSpec(scenario, law, steps, run_dir / "bags" / name,
                               run_dir / "logs" / name)
                prefix = f"[{i}/{len(pairs)}] {scenario} {law}:"
                print(f"{prefix} starting {steps} steps", flush=True)
                wall = run_one(domain, spec, prefix, [], env, priorities,
                               visualizer=getattr(args, "visualizer", True),
                               robot_config=getattr(args, "robot_config", ""))
                print(f"{prefix} done, {steps / 1000:.2f} s simulated in {wall:.1f} s wall "
                      f"({steps / 1000 / wall:.2f}x real time incl. start-up)", flush=True)
                bags.append(spec.bag)
    except GraphRunError as exc:
        print(f"delta_experiment: {exc}", file=sys.stderr, flush=True)
        return 1
    return analyze_run(run_dir, bags, args.laws)


def analyze_run(run_dir: Path, bags: list[Path], laws: list[str]) -> int:
    """``delta_analyze`` on the run's bags, then Tables 3/4 beside the paper's numbers."""
    import json
    from types import SimpleNamespace

    from delta_bag.analyze import main as analyze_main
    from delta_experiment.results import write_results

    out = run_dir / "analysis"
    print("delta_experiment: analysing the bags (delta_analyze)", flush=True)
    # One animation per scenario (its first law's bag) next to the figures.
    argv = [*map(str, bags), "--out", str(out), "--animate-per-scenario", "--no-progress"]
    if "tdcios" in laws:
        argv += ["--baseline", "tdcios"]
    elif "tdcios_rv" in laws:
        argv += ["--baseline", "tdcios_rv"]
    code = analyze_main(argv)
    if code != 0:
        return code
    metrics = json.loads((out / "metrics.json").read_text())
    results: dict[str, dict[str, SimpleNamespace]] = {}
    for scenario in metrics["scenarios"]:
        for run in scenario["runs"]:
            results.setdefault(scenario["scenario"], {})[run["law"]] = SimpleNamespace(
                rmse=run["rmse"], mae=run["mae"], rmse_norm=run["rmse_norm"],
                mae_max=run["mae_max"])
    table = write_results(run_dir, results, {"mode": "lockstep graph", "bags": bags},
                          label="sim graph")
    print()
    print("## Tables 3 and 4: simulation over the ROS 2 graph beside the paper")
    print()
    print(table)
    print(f"Run folder: {run_dir} (bags/, analysis/ with figures, logs/, results.json, "
          "tables.md)")
    return 0
