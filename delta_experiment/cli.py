"""``delta_experiment``: run the paper's experiment and print Tables 3/4 beside the paper's.

By default every node runs as its own process over DDS (lockstep), the recorder writes a
bag per run and the tables come from the bags. ``--headless`` runs plant and controller in
one process without ROS (fast sweeps, and the reference for the lockstep test).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

LAWS = ("tdcfos", "tdcios", "tdc")
SCENARIOS = ("scenario1", "scenario2")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="delta_experiment", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--headless", action="store_true",
                        help="plant and controller in one process, no DDS")
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    parser.add_argument("--laws", nargs="+", default=["tdcfos", "tdcios"], choices=LAWS)
    parser.add_argument("--out", default="runs", help="parent folder of the run folder")
    parser.add_argument("--seed", type=int, default=0, help="plant noise seed")
    parser.add_argument("--settle", type=float, default=0.2,
                        help="seconds of rest recorded after the path ends")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="stop each run after this many 1 ms steps (quick checks)")
    parser.add_argument("--realtime-priority", default="auto", metavar="auto|off|N",
                        help="SCHED_FIFO for the graph's nodes: simulator and controller at "
                        "N, trajectory N-1, recorder N+1 (it sleeps between takes); auto "
                        "(default) = 50 where the kernel permits it (root, CAP_SYS_NICE, "
                        "ulimit -r), else off")
    return parser


def run_headless(args: argparse.Namespace) -> int:
    from delta_experiment.headless import run_episode
    from delta_experiment.results import new_run_dir, write_results

    run_dir = new_run_dir(args.out, "headless")
    results: dict[str, dict[str, object]] = {}
    extra: dict[str, object] = {"mode": "headless", "runs": {}}
    total = len(args.scenarios) * len(args.laws)
    index = 0
    for scenario in args.scenarios:
        for law in args.laws:
            index += 1
            print(f"[{index}/{total}] {scenario} {law}: running headless ...", flush=True)
            record = run_episode(law, scenario, seed=args.seed, settle_s=args.settle,
                                 max_steps=args.max_steps)
            m = record.metrics
            results.setdefault(scenario, {})[law] = m
            sim_s = len(record.t) * 1e-3
            extra["runs"][f"{scenario}_{law}"] = {
                "steps": len(record.t), "wall_s": record.wall_time_s,
                "real_time_factor": sim_s / record.wall_time_s, "fault": record.fault,
                "tau_peak": np.abs(record.tau).max(axis=0),
            }
            note = f", FAULT {record.fault}" if record.fault else ""
            print(f"[{index}/{total}] {scenario} {law}: {len(record.t)} steps in "
                  f"{record.wall_time_s:.1f} s ({sim_s / record.wall_time_s:.1f}x real time), "
                  f"RMSE norm {m.rmse_norm:.4f} rad, MAE max {m.mae_max:.4f} rad{note}",
                  flush=True)
            np.savez_compressed(run_dir / f"{scenario}_{law}.npz", t=record.t, q=record.q,
                                q_true=record.q_true, q_d=record.q_d, tau=record.tau,
                                tau_applied=record.tau_applied, plate=record.plate,
                                plate_d=record.plate_d)
    table = write_results(run_dir, results, extra, label="sim headless")
    print()
    print(table)
    print(f"Run folder: {run_dir}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.headless:
        return run_headless(args)
    from delta_experiment.graph import run_graph

    return run_graph(args)


if __name__ == "__main__":
    sys.exit(main())
