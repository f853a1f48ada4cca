"""``delta_experiment``: run the paper's experiment and print Tables 3/4 beside the paper's.

By default every node runs as its own process over DDS (lockstep), started once for all
runs (the law is switched by a parameter set, the simulator reset by a service between
runs), the recorder writes a bag per run and the tables come from the bags;
``--composed`` runs the same nodes in one process. ``--headless`` runs plant and controller in
one process without ROS (fast sweeps, and the reference for the lockstep test).

The laws are labels of ``delta_experiment.variants``: ``tdcfos``, ``tdcios`` (ė from the
sampled error, the λ → 0 limit of TDCFOS), ``tdcios_rv`` (ė = q̇_d − q̇, eq. 7 literally),
``tdc``, ``tdc_rv``. After the tables, the seeded statistics (headless, encoder noise and a
random initial offset per seed, config/experiment.yaml) give each figure and each
reduction with its 95 % bootstrap interval (``--seeds 0`` skips them).
"""

from __future__ import annotations

import argparse
import functools
import multiprocessing
import signal
import sys
import time

import numpy as np

from delta_experiment.variants import DEFAULT_LABELS, VARIANTS, variant

LAWS = tuple(VARIANTS)
SCENARIOS = ("scenario1", "scenario2")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="delta_experiment", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--headless", action="store_true",
                        help="plant and controller in one process, no DDS")
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    parser.add_argument("--laws", nargs="+", default=list(DEFAULT_LABELS), choices=LAWS,
                        help="law variants to run (default: %(default)s)")
    parser.add_argument("--robot-config", default="", metavar="FILE",
                        help="robot description (default: config/robot.yaml; e.g. "
                        "config/robot_hardware_like.yaml)")
    parser.add_argument("--out", default="runs", help="parent folder of the run folder")
    parser.add_argument("--seed", type=int, default=0, help="plant noise seed")
    parser.add_argument("--settle", type=float, default=0.2,
                        help="seconds of rest recorded after the path ends")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="stop each run after this many 1 ms steps (quick checks)")
    parser.add_argument("--seeds", type=int, default=None, metavar="N",
                        help="seeded headless repeats per (law, scenario) for the 95 %% "
                        "intervals (default: statistics.seeds of config/experiment.yaml; "
                        "0 = no statistics)")
    parser.add_argument("--composed", action="store_true",
                        help="run the graph's nodes in one process (delta_compose: the "
                        "same nodes, topics and bags; loops on one thread) instead of one "
                        "process per node")
    parser.add_argument("--no-visualizer", dest="visualizer", action="store_false",
                        help="graph without delta_visualizer (bags without /robot_markers "
                        "and /robot_description)")
    parser.add_argument("--effort", action="store_true",
                        help="instead of the experiment: the matched-effort study (headless "
                        "k_d and λ sweeps, RMSE norm against torque total variation, "
                        "TDCIOS at TDCFOS's TV and at equal stability margin)")
    parser.add_argument("--realtime-priority", default="auto", metavar="auto|off|N",
                        help="SCHED_FIFO for the graph's nodes: simulator and controller at "
                        "N, trajectory N-1, recorder N+1 (it sleeps between takes); auto "
                        "(default) = 50 where the kernel permits it (root, CAP_SYS_NICE, "
                        "ulimit -r), else off")
    return parser


def run_headless(args: argparse.Namespace) -> int:
    from delta_experiment.headless import run_episode
    from delta_experiment.results import new_run_dir, write_results

    run_dir = args.run_dir = new_run_dir(args.out, "headless")
    results: dict[str, dict[str, object]] = {}
    extra: dict[str, object] = {"mode": "headless", "runs": {},
                                "robot_config": args.robot_config or "config/robot.yaml"}
    total = len(args.scenarios) * len(args.laws)
    index = 0
    for scenario in args.scenarios:
        for label in args.laws:
            index += 1
            law = variant(label)
            print(f"[{index}/{total}] {scenario} {label}: running headless ...", flush=True)
            record = run_episode(law.law, scenario, robot_cfg=args.robot,
                                 params=law.params(), seed=args.seed,
                                 settle_s=args.settle, max_steps=args.max_steps)
            m = record.metrics
            results.setdefault(scenario, {})[label] = m
            sim_s = len(record.t) * 1e-3
            extra["runs"][f"{scenario}_{label}"] = {
                "steps": len(record.t), "wall_s": record.wall_time_s,
                "real_time_factor": sim_s / record.wall_time_s, "fault": record.fault,
                "tau_peak": np.abs(record.tau).max(axis=0),
                "torque_variation": record.torque_variation,
            }
            note = f", FAULT {record.fault}" if record.fault else ""
            print(f"[{index}/{total}] {scenario} {label}: {len(record.t)} steps in "
                  f"{record.wall_time_s:.1f} s ({sim_s / record.wall_time_s:.1f}x real time), "
                  f"RMSE norm {m.rmse_norm:.4g} rad, MAE max {m.mae_max:.4g} rad{note}",
                  flush=True)
            np.savez_compressed(run_dir / f"{scenario}_{label}.npz", t=record.t, q=record.q,
                                q_true=record.q_true, q_d=record.q_d, tau=record.tau,
                                tau_applied=record.tau_applied, tau_drive=record.tau_drive,
                                plate=record.plate,
                                plate_d=record.plate_d)
    table = write_results(run_dir, results, extra, label="sim headless")
    print()
    print(table)
    print(f"Run folder: {run_dir}")
    return 0


class SeedStatistics:
    """The seeded repeats (headless, a process pool), run in the background or at once.

    In the background (:meth:`start` once the graph's last episode is done, :meth:`finish`
    after its tables): the pool runs while the nodes stop, the bags are analysed and the
    figures drawn. Started
    before the graph instead, its normal-scheduled workers were meant to take only the CPU
    the SCHED_FIFO loop leaves idle, but the graph ran about 1.5x slower (each of the
    loop's wake-ups then preempts a busy CPU; measured at load 4-10). Results are the same
    either way (seeded, headless).
    """

    def __init__(self, args: argparse.Namespace, settings: object) -> None:
        self.args, self.settings = args, settings
        self.study: object = None
        self.error: BaseException | None = None
        self.quiet = False
        self.latest = ""
        self._thread: object = None

    @classmethod
    def prepare(cls, args: argparse.Namespace) -> SeedStatistics | int:
        """The settings checked before anything runs; 2 (and one line) if they are bad."""
        from delta_experiment.statistics import StatisticsConfigError, StatisticsSettings

        try:
            changes = {} if args.seeds is None else {"seeds": args.seeds}
            settings = StatisticsSettings.from_config(**changes)
        except StatisticsConfigError as exc:
            print(f"delta_experiment: {exc}", file=sys.stderr, flush=True)
            return 2
        return cls(args, settings)

    def _progress(self, line: str) -> None:
        self.latest = line
        if not self.quiet:
            print(f"delta_experiment: {line}", flush=True)

    def describe(self) -> str:
        s, args = self.settings, self.args
        return (f"statistics, {s.seeds} seeds x {len(args.laws)} laws x "
                f"{len(args.scenarios)} scenarios, headless on {s.worker_count()} processes")

    def _run(self) -> None:
        from delta_experiment.statistics import seed_study

        try:
            self.study = seed_study(self.args.laws, self.args.scenarios, self.settings,
                                    progress=self._progress, robot=self.args.robot)
        except BaseException as exc:  # reported by finish()
            self.error = exc

    def start(self, announce: bool = True) -> None:
        """Run in a thread from now on (progress kept quiet until :meth:`finish`);
        ``announce=False``: the line that says so comes with :meth:`announce`."""
        import threading

        self.quiet = True
        if announce:
            self.announce()
        self._thread = threading.Thread(target=self._run, name="statistics", daemon=True)
        self._thread.start()

    def announce(self) -> None:
        print(f"delta_experiment: {self.describe()}, in the background", flush=True)

    def join(self) -> None:
        """Wait for the background run to end, printing nothing."""
        if self._thread is not None:
            self._thread.join()

    def finish(self) -> int:
        """Wait (or run now, if not started), then print and write the results."""
        from delta_experiment.statistics import format_statistics, write_study

        if self._thread is None:
            print(f"delta_experiment: {self.describe()}", flush=True)
            self._run()
        else:
            self.quiet = False
            if self._thread.is_alive() and self.latest:
                print(f"delta_experiment: {self.latest}", flush=True)
            self._thread.join()
        if self.error is not None:
            raise self.error
        text = format_statistics(self.study)
        run_dir = getattr(self.args, "run_dir", None)
        if run_dir is not None:
            (run_dir / "statistics.md").write_text(text + "\n")
            write_study(self.study, run_dir / "statistics.json")
        print()
        print("## Statistics over seeds (headless)")
        print()
        print(text)
        return 0


def run_statistics(args: argparse.Namespace) -> int:
    """The seeded repeats, printed and written as ``statistics.md`` / ``statistics.json``."""
    stats = SeedStatistics.prepare(args)
    return stats if isinstance(stats, int) else stats.finish()


def run_effort(args: argparse.Namespace) -> int:
    """``--effort``: the matched-effort study, printed and written to a run folder."""
    from delta_experiment.effort import (
        EffortConfigError,
        EffortSettings,
        format_effort,
        run_effort_study,
        write_effort,
    )
    from delta_experiment.results import new_run_dir
    from delta_experiment.statistics import StatisticsConfigError

    try:
        changes: dict[str, object] = {"max_steps": args.max_steps}
        if args.seeds:
            changes["seeds"] = args.seeds
        settings = EffortSettings.from_config(**changes)
    except (EffortConfigError, StatisticsConfigError) as exc:
        print(f"delta_experiment: {exc}", file=sys.stderr, flush=True)
        return 2
    run_dir = new_run_dir(args.out, "effort")
    print(f"delta_experiment: matched-effort study, headless, output in {run_dir}", flush=True)
    study = run_effort_study(args.scenarios, settings,
                             progress=lambda line: print(f"delta_experiment: {line}",
                                                         flush=True))
    written = write_effort(study, run_dir)
    print()
    print(format_effort(study))
    for path in written:
        print(f"wrote {path}")
    return 0


#: Signals that end the job as Ctrl-C does: a terminal's hang-up, and ``kill``'s default.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)
EXIT_INTERRUPTED = 130


def _interrupt(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: list[str] | None = None) -> int:
    """Console script ``delta_experiment``.

    SIGINT, SIGTERM and SIGHUP end the job the same way: the nodes it started are stopped
    (SIGINT to each, then SIGTERM and SIGKILL of their process groups: ``ProcessSet``), so
    the recorder closes the bag it writes and no node outlives the runner; the seeded
    statistics' workers are ended; one line on stderr, exit status 130. (SIGTERM used to
    end the runner at once and leave every node running.)"""
    for signum in STOP_SIGNALS:
        signal.signal(signum, _interrupt)
    try:
        return _main(argv)
    except KeyboardInterrupt as exc:
        for worker in multiprocessing.active_children():  # the statistics' pool
            worker.kill()
        print(f"delta_experiment: stopped by {exc or 'SIGINT'}: every node it started has "
              "ended; the bags of the episodes done so far are kept", file=sys.stderr,
              flush=True)
        return EXIT_INTERRUPTED


def _main(argv: list[str] | None) -> int:
    started = time.monotonic()
    args = build_parser().parse_args(argv)
    args.started = started
    if args.effort:
        code = run_effort(args)
        print(f"delta_experiment: done in {time.monotonic() - started:.1f} s wall", flush=True)
        return code
    if args.seeds is not None and args.seeds != 0 and args.seeds < 2:
        print("delta_experiment: --seeds must be 0 or at least 2", file=sys.stderr)
        return 2
    from delta_common.config import ConfigError
    from delta_common.robot_config import load_robot_config

    try:
        args.robot = load_robot_config(args.robot_config or None)
    except ConfigError as exc:
        print(f"delta_experiment: --robot-config: {exc}", file=sys.stderr)
        return 2
    stats: SeedStatistics | None = None
    if args.seeds != 0 and args.max_steps is None:
        prepared = SeedStatistics.prepare(args)
        if isinstance(prepared, int):
            return prepared
        stats = prepared
    if args.headless:
        code = run_headless(args)
    else:
        from delta_experiment.graph import run_graph

        if stats is not None:
            # From the last episode's end on (the graph is idle, its nodes stopping),
            # beside the analysis (tables, figures): run beside the lockstep graph instead,
            # the pool slowed the SCHED_FIFO loop ~1.5x.
            args.on_last_episode = functools.partial(stats.start, announce=False)
            args.on_graph_done = stats.announce
        code = run_graph(args)
    if code == 0 and stats is not None:
        code = stats.finish()
    elif stats is not None:
        stats.join()  # the graph failed: let the pool end, say nothing more
    elif args.seeds != 0 and args.max_steps is not None:
        print("delta_experiment: statistics skipped (--max-steps cuts the episodes short)",
              flush=True)
    job = getattr(args, "figure_job", None)
    if job is not None:
        figures = job.finish()
        code = code or figures
    print(f"delta_experiment: done in {time.monotonic() - started:.1f} s wall", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
