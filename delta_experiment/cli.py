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


def run_statistics(args: argparse.Namespace) -> int:
    """The seeded repeats, printed and written as ``statistics.md`` / ``statistics.json``."""
    from delta_experiment.statistics import (
        StatisticsConfigError,
        StatisticsSettings,
        format_statistics,
        seed_study,
        write_study,
    )

    try:
        changes = {} if args.seeds is None else {"seeds": args.seeds}
        settings = StatisticsSettings.from_config(**changes)
    except StatisticsConfigError as exc:
        print(f"delta_experiment: {exc}", file=sys.stderr, flush=True)
        return 2
    print(f"delta_experiment: statistics, {settings.seeds} seeds x {len(args.laws)} laws x "
          f"{len(args.scenarios)} scenarios, headless on {settings.worker_count()} "
          "processes", flush=True)
    study = seed_study(args.laws, args.scenarios, settings,
                       progress=lambda line: print(f"delta_experiment: {line}", flush=True),
                       robot=args.robot)
    text = format_statistics(study)
    run_dir = getattr(args, "run_dir", None)
    if run_dir is not None:
        (run_dir / "statistics.md").write_text(text + "\n")
        write_study(study, run_dir / "statistics.json")
    print()
    print("## Statistics over seeds (headless)")
    print()
    print(text)
    return 0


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


def main(argv: list[str] | None = None) -> int:
    started = time.monotonic()
    args = build_parser().parse_args(argv)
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
    if args.headless:
        code = run_headless(args)
    else:
        from delta_experiment.graph import run_graph

        code = run_graph(args)
    if code == 0 and args.seeds != 0:
        if args.max_steps is None:
            code = run_statistics(args)
        else:
            print("delta_experiment: statistics skipped (--max-steps cuts the episodes short)",
                  flush=True)
    print(f"delta_experiment: done in {time.monotonic() - started:.1f} s wall", flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
