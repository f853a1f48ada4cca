"""The experiment over the ROS 2 graph: lockstep, one bag per run, the graph started once.

The runner starts the graph once, in one leased ROS domain with discovery kept on this
host: every node its own process (the default, what the mission describes), or all of
them in one ``delta_compose`` process (``--composed``). Then every (scenario, law) episode
runs through the same nodes: between two episodes the runner's own node
(:mod:`delta_experiment.episodes`) ends the episode, sets the next law on the controller
(a parameter set), the scenario on the trajectory, the next bag
(``<run>/bags/<scenario>_<law>``) on the recorder, and resets the simulator (a service):
a fresh plant, stamps from 0, so every episode is the same as in a graph of its own
(bit-identical to the headless loop). The simulator reports the end of each episode on
``/diagnostics``. After the last one the recorder is stopped (SIGINT: the bag is closed
cleanly), then the other nodes all at once (SIGINT, SIGTERM, then SIGKILL of the process
group).
Progress comes from the simulator's log. At the end ``delta_analyze`` reads the bags and
the runner prints Tables 3/4 from them.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from delta_common.config import fastdds_profile_env, load_scenarios
from delta_common.processes import ProcessSet, lease_domain_id
from delta_common.realtime import DEFAULT_LOOP_PRIORITY, MAX_PRIORITY, fifo_permitted
from delta_common.robot_config import RobotConfig, load_robot_config
from delta_experiment.variants import variant
from delta_traj.trajectory import PickAndPlaceTrajectory

if TYPE_CHECKING:
    from delta_experiment.episodes import GraphClient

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
    # The visualiser at the lowest SCHED_FIFO priority: it never takes a core from the
    # loop (it falls behind instead; its queues hold 10 s), yet the machine's other
    # processes cannot starve it either: the graph that stays up waits at each episode's
    # end for its last frames (at normal scheduling on a busy machine it once needed more
    # than 30 s for them).
    return {"simulator": top, "controller": top, "trajectory": top - 1,
            "recorder": recorder, "visualizer": 1}


def describe_priorities(priorities: dict[str, int]) -> str:
    """One line for the runner's log: who runs under SCHED_FIFO."""
    if not any(priorities.values()):
        return "normal scheduling (SCHED_FIFO off or not permitted here)"
    return "SCHED_FIFO " + ", ".join(f"{n} {p}" if p else f"{n} normal"
                                     for n, p in priorities.items())


class GraphRunError(RuntimeError):
    """A node of the graph failed (exit status, timeout); the message names it."""


@dataclass(frozen=True)
class Episode:
    """One (scenario, law) run of the graph and its bag."""

    scenario: str
    law: str  # law label of delta_experiment.variants (tdcfos, tdcios, tdcios_rv, ...)
    steps: int
    bag: Path

    @property
    def name(self) -> str:
        return f"{self.scenario}_{self.law}"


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
            if "[delta_simulator]" in line and "progress:" in line:
                print(f"{self.prefix} {line.split('progress:', 1)[1].strip()}", flush=True)


#: ROS node name of each node of the graph (the sections of a params file).
NODE_NAMES = {"recorder": "delta_recorder", "controller": "delta_controller",
              "trajectory": "delta_trajectory", "simulator": "delta_simulator",
              "visualizer": "delta_visualizer"}
#: Module of each node (``python -m``), one process each.
NODE_MODULES = {"recorder": "delta_bag.recorder_node", "controller": "delta_control.node",
                "trajectory": "delta_traj.node", "simulator": "delta_sim.node",
                "visualizer": "delta_viz.node"}


def graph_parameters(first: Episode, priorities: dict[str, int],
                     visualizer: bool = True,
                     robot_config: str = "") -> dict[str, dict[str, object]]:
    """The start-up parameters of each node (by graph name): the first episode's, plus what
    keeps the graph up between episodes. One table for both layouts. ``robot_config`` (a
    robot YAML file, '' = the shipped one) goes to the simulator, the trajectory node and
    the visualizer, and its drive limit to the controller's ``torque_limit``."""
    prio = {n: (priorities or {}).get(n, 0) for n in NODES}
    robot = {"robot_config": str(Path(robot_config).resolve())} if robot_config else {}
    # The controller knows no robot file: its torque_limit (docs/control.md) follows the
    # drive of the robot the simulator runs, as run_episode does headless.
    limit = load_robot_config(robot_config).drive_torque_limit if robot_config else None
    torque_limit = {"torque_limit": [float(limit)] * 3} if limit else {}
    # No use_sim_time for controller and trajectory: their time is the stamps of the
    # messages they take, and rclpy's /clock reader would cost the simulator two deliveries
    # per step (docs/benchmarks.md, variant sim_time). /clock is still published and
    # recorded.
    params: dict[str, dict[str, object]] = {
        "recorder": {"bag_path": str(first.bag), "scenario": first.scenario,
                     "law": first.law, "realtime_priority": prio["recorder"]},
        "controller": {**variant(first.law).params().to_ros_parameters(), **torque_limit,
                       "recorders": 1, "realtime_priority": prio["controller"]},
        "trajectory": {"scenario": first.scenario, "recorders": 1,
                       "realtime_priority": prio["trajectory"], **robot},
        "simulator": {"mode": "lockstep", "steps": first.steps,
                      "expected_subscribers": 3 + int(visualizer), "recorders": 1,
                      "lockstep_timeout": 30.0, "after_steps": "wait_for_reset",
                      "realtime_priority": prio["simulator"], **robot},
    }
    if visualizer:
        # The reference from the scenario, not /reference: one delivery per step fewer for
        # the trajectory node (docs/visualization.md).
        params["visualizer"] = {"scenario": first.scenario, "law": first.law,
                                "reference_source": "scenario", "recorders": 1,
                                "after_readers": 3, "realtime_priority": prio["visualizer"],
                                **robot}
    return params


def _ros_value(value: object) -> str:
    """``-p name:=value`` text of a parameter value (YAML, as rcl parses it)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_ros_value(v) for v in value) + "]"
    return str(value)


class GraphProcesses:
    """The graph's processes: one per node (the default), or one ``delta_compose``."""

    def __init__(self, procs: ProcessSet, params: dict[str, dict[str, object]],
                 composed: bool, run_dir: Path) -> None:
        self.procs, self.composed = procs, composed
        if composed:
            import yaml

            sections = {NODE_NAMES[n]: {"ros__parameters": values}
                        for n, values in params.items()}
            path = run_dir / "graph_params.yaml"
            path.write_text(yaml.safe_dump(sections, sort_keys=False))
            # The critical path first in its scheduler; every node in the one process.
            kinds = [n for n in ("simulator", "controller", "trajectory", "recorder",
                                 "visualizer") if n in params]
            procs.start("graph", [sys.executable, "-m", "delta_common.compose", *kinds,
                                  "--ros-args", "--params-file", str(path)])
            self.log = procs["graph"].log_path
        else:
            argvs = {n: node_argv(NODE_MODULES[n], *(f"{k}:={_ros_value(v)}"
                                                      for k, v in values.items()))
                     for n, values in params.items()}
            start_in_order(procs, argvs)
            self.log = procs["simulator"].log_path

    def check_alive(self, during: str) -> None:
        for proc in self.procs.exited():
            raise GraphRunError(f"{proc.name} exited with status {proc.returncode} during "
                                f"{during}; log: {proc.log_path}")

    def stop_recorder(self) -> None:
        """Stop the recorder (composed: the whole process); the last bag is closed."""
        name = "graph" if self.composed else "recorder"
        result = self.procs[name].stop()
        if not result.clean:
            raise GraphRunError(f"{name} did not stop cleanly ({result}); log: "
                                f"{self.procs[name].log_path}")

    def stop_others(self) -> None:
        """The other nodes, all at once (SIGINT to each, then each waited for): they have
        nothing left to do, and one after the other took ~0.15 s each."""
        self.procs.stop_all(together=True)


def switch_episode(client: GraphClient, episode: Episode | None,
                   visualizer: bool) -> dict[str, float]:
    """End the episode that ran and set up ``episode`` (None: the last one ended); the
    wall seconds of each part.

    The trajectory and the visualiser take their parameters at their reset (after their
    last outputs of the episode, with the episode's path), the controller at once (so its
    reset, which answers the episode's last state, comes first); the recorder's next bag
    and the simulator's reset come last (docs/executor.md, "A graph that stays up").
    """
    times: dict[str, float] = {}
    mark = time.monotonic()

    def lap(name: str) -> None:
        nonlocal mark
        now = time.monotonic()
        times[name] = now - mark
        mark = now

    if episode is not None:
        client.set_parameters("delta_trajectory", {"scenario": episode.scenario})
    client.call_all([("delta_controller", "reset"), ("delta_trajectory", "reset")])
    lap("controller+trajectory")
    if visualizer:  # after the trajectory's reset: it draws the trajectory's last points
        if episode is not None:
            client.set_parameters("delta_visualizer", {"scenario": episode.scenario,
                                                       "law": episode.law})
        client.trigger("delta_visualizer")
        lap("visualizer")
    if episode is None:
        return times
    client.set_parameters("delta_controller", variant(episode.law).switch_parameters())
    client.set_parameters("delta_recorder", {"bag_path": str(episode.bag),
                                             "scenario": episode.scenario,
                                             "law": episode.law})
    client.trigger("delta_recorder", "next_bag")
    lap("law+bag")
    client.set_parameters("delta_simulator", {"steps": episode.steps})
    client.trigger("delta_simulator")
    lap("simulator")
    return times


def run_episodes(domain: int, episodes: list[Episode], run_dir: Path, env: dict[str, str],
                 priorities: dict[str, int], *, visualizer: bool = True,
                 composed: bool = False, robot_config: str = "",
                 on_last_episode: Callable[[], None] | None = None) -> dict[str, float]:
    """Start the graph once, run every episode through it, stop it; wall times (s).

    ``on_last_episode`` is called once the last episode is done and the runner's own DDS
    participant is closed, before the nodes are stopped (the seed statistics start there:
    the loop is idle, and nothing forks beside a live participant).
    """
    from delta_experiment.episodes import GraphClient, GraphClientError

    started = time.monotonic()
    walls: dict[str, float] = {}
    params = graph_parameters(episodes[0], priorities, visualizer, robot_config)
    with ProcessSet(domain, run_dir / "logs", extra_env=env) as procs:
        graph = GraphProcesses(procs, params, composed, run_dir)
        # Its communication threads just above the visualiser (see GraphClient).
        client = GraphClient(domain, env, priority=2 if priorities.get("visualizer") else 0)
        try:
            tail = ProgressTail(graph.log, "")
            for i, episode in enumerate(episodes, 1):
                prefix = tail.prefix = f"[{i}/{len(episodes)}] {episode.scenario} " \
                                       f"{episode.law}:"
                print(f"{prefix} starting {episode.steps} steps", flush=True)
                begun = time.monotonic()
                if i > 1:
                    parts = switch_episode(client, episode, visualizer)
                    walls[f"switch_{i}"] = time.monotonic() - begun
                    print(f"{prefix} switched in {walls[f'switch_{i}']:.2f} s ("
                          + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()) + ")",
                          flush=True)
                deadline = time.monotonic() + WALL_PER_SIM_S * episode.steps / 1000.0 + \
                    (STARTUP_BUDGET_S if i == 1 else 10.0)
                while client.episode_state() != (i, "done"):
                    time.sleep(0.01)
                    tail.poll()
                    graph.check_alive(f"{episode.scenario}/{episode.law}")
                    number, state = client.episode_state()
                    if number == i and state not in ("running", "done", ""):
                        raise GraphRunError(f"episode {i} ended '{state}'; log: {graph.log}")
                    if time.monotonic() > deadline:
                        raise GraphRunError(f"simulator did not finish {episode.steps} steps "
                                            f"in time; log: {graph.log}")
                tail.poll()
                wall = time.monotonic() - begun
                if i == 1:
                    walls["start_up_and_first"] = time.monotonic() - started
                walls[episode.name] = wall
                print(f"{prefix} done, {episode.steps / 1000:.2f} s simulated in {wall:.1f} s "
                      f"wall ({episode.steps / 1000 / wall:.2f}x real time"
                      + (", incl. start-up of the graph)" if i == 1 else ")"), flush=True)
            switch_episode(client, None, visualizer)
        except GraphClientError as exc:
            raise GraphRunError(str(exc)) from None
        finally:
            client.close()
        if on_last_episode is not None:
            on_last_episode()
        graph.stop_recorder()
        graph.stop_others()
    walls["graph_total"] = time.monotonic() - started
    return walls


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
    env = fastdds_profile_env()
    composed = bool(getattr(args, "composed", False))
    episodes = [Episode(s, law, steps_for(s, args.settle, args.max_steps,
                                          getattr(args, "robot", None)),
                        run_dir / "bags" / f"{s}_{law}")
                for s in args.scenarios for law in args.laws]
    layout = "one process (delta_compose)" if composed else "one process per node"
    print(f"delta_experiment: {len(episodes)} runs over the ROS 2 graph (lockstep, {layout}, "
          f"started once), output in {run_dir}", flush=True)
    print(f"delta_experiment: {describe_priorities(priorities)}", flush=True)
    try:
        with lease_domain_id(RUNNER_DOMAINS) as domain:
            print(f"delta_experiment: ROS domain {domain}, discovery on localhost only",
                  flush=True)
            walls = run_episodes(domain, episodes, run_dir, env, priorities,
                                 visualizer=getattr(args, "visualizer", True),
                                 composed=composed,
                                 robot_config=getattr(args, "robot_config", ""),
                                 on_last_episode=getattr(args, "on_last_episode", None))
    except GraphRunError as exc:
        print(f"delta_experiment: {exc}", file=sys.stderr, flush=True)
        return 1
    steps = sum(e.steps for e in episodes)
    print(f"delta_experiment: graph done, {len(episodes)} episodes ({steps / 1000:.1f} s "
          f"simulated) in {walls['graph_total']:.1f} s wall from start-up to the last bag",
          flush=True)
    args.graph_walls = walls
    if getattr(args, "on_graph_done", None) is not None:
        args.on_graph_done()
    return analyze_run(run_dir, [e.bag for e in episodes], args.laws, args)


class FigureJob:
    """The figures and animations of the run's bags, drawn by ``delta_analyze`` in a process
    of its own while the runner goes on (the statistics); :meth:`finish` waits for it."""

    def __init__(self, argv: list[str], out: Path) -> None:
        import subprocess

        out.mkdir(parents=True, exist_ok=True)
        self.log = out / "figures.log"
        self.started = time.monotonic()
        with self.log.open("wb") as stream:
            self.proc = subprocess.Popen([sys.executable, "-m", "delta_bag.analyze", *argv],
                                         stdout=stream, stderr=subprocess.STDOUT)

    def finish(self) -> int:
        code = self.proc.wait()
        lines = self.log.read_text(errors="replace").splitlines()
        wrote = [line for line in lines if line.startswith("wrote ")]
        for line in wrote:
            if not line.endswith((".csv", ".json")):
                print(line, flush=True)
        print(f"delta_experiment: figures and animations drawn beside the statistics, "
              f"{time.monotonic() - self.started:.1f} s wall (log {self.log})", flush=True)
        if code != 0:
            print(f"delta_experiment: drawing the figures failed (status {code}): "
                  + " ".join(lines[-3:]), file=sys.stderr, flush=True)
        return code


def analyze_run(run_dir: Path, bags: list[Path], laws: list[str],
                args: argparse.Namespace | None = None) -> int:
    """``delta_analyze`` on the run's bags, then Tables 3/4 beside the paper's numbers.

    The tables come first (``--no-figures``: the bags' metrics only); the figures and one
    animation per scenario are drawn afterwards by a :class:`FigureJob` (kept on ``args``
    as ``figure_job`` for the caller to finish; without ``args``, finished here).
    """
    import json
    from types import SimpleNamespace

    from delta_bag.analyze import main as analyze_main
    from delta_experiment.results import write_results

    out = run_dir / "analysis"
    print("delta_experiment: analysing the bags (delta_analyze)", flush=True)
    argv = [*map(str, bags), "--out", str(out)]
    if "tdcios" in laws:
        argv += ["--baseline", "tdcios"]
    elif "tdcios_rv" in laws:
        argv += ["--baseline", "tdcios_rv"]
    code = analyze_main([*argv, "--no-figures"])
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
    # One animation per scenario (its first law's bag) next to the figures.
    job = FigureJob([*argv, "--animate-per-scenario", "--no-progress"], out)
    print()
    print("## Tables 3 and 4: simulation over the ROS 2 graph beside the paper")
    print()
    print(table)
    print(f"Run folder: {run_dir} (bags/, analysis/ with figures, logs/, results.json, "
          "tables.md)", flush=True)
    if args is not None:
        if getattr(args, "started", None) is not None:
            print(f"delta_experiment: tables {time.monotonic() - args.started:.1f} s wall after "
                  "the command", flush=True)
        args.figure_job = job
        return 0
    return job.finish()
