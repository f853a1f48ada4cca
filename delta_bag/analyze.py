"""``delta_analyze BAG [BAG ...]``: tracking-error tables and figures from recorded bags.

Prints the tables of the paper's layout (Tables 3, 4) as Markdown: per joint the RMSE and
MAE (maximum absolute error) of every run, the aggregates (‖RMSE‖₂ and the largest MAE),
the reductions of every run against its scenario's baseline (the first bag of that
scenario, or ``--baseline LAW``), and the chattering (total variation of the torque per
second). ``--compare`` prints instead the tables side by side with the paper's (both unit
readings), TDCFOS's reduction against every other law and the split of its reduction
against ``tdcios_rv`` into the ė estimator's and the fractional order's shares
(``delta_experiment.tables``). With ``--out DIR`` it also writes ``DIR/metrics.csv``,
``DIR/metrics.json`` and the figures (PNG; ``--no-figures`` to skip them). ``--animate``
writes an animation of each bag (``--animate-per-scenario``: of the first bag of each
scenario): the Delta in 3D over its reference path and the joint errors below, MP4 (or GIF
without an encoder), at real time or ``--speed``, with a progress bar
(:mod:`delta_viz.animation`).

Scenario and law of a bag come from ``--label`` (``scenario_law`` or ``scenario/law``;
one per bag, in order), else from the bag's metadata (written by the recorder's
``scenario``/``law`` parameters), else from its folder name ``<scenario>_<law>``.

A missing topic, an empty, corrupt or unclosed bag, wrong message types, or a bag of
another robot: one line on stderr and exit status 2, never a traceback (``--debug``
shows one).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from delta_bag.errors import EXIT_BAD_INPUT, BagError, bad_input, one_line

PROG = "delta_analyze"


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``delta_analyze``."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="RMSE/MAE tables (paper Tables 3-4) and figures from bags.")
    parser.add_argument("bags", nargs="+", metavar="BAG", help="rosbag2 folder (or .mcap/.db3)")
    parser.add_argument("--label", action="append", default=[], metavar="SCENARIO_LAW",
                        help="name of the n-th bag: scenario_law, scenario/law or law")
    parser.add_argument("--baseline", metavar="LAW",
                        help="law each scenario's runs are compared with (default: first bag)")
    parser.add_argument("--out", metavar="DIR", type=Path,
                        help="write metrics.csv, metrics.json and the figures here")
    parser.add_argument("--compare", action="store_true",
                        help="Tables 3/4 beside the paper's (both unit readings), reductions "
                        "and the estimator / fractional-order split")
    parser.add_argument("--no-figures", action="store_true", help="tables only")
    animation = parser.add_argument_group(
        "animation", "the Delta in 3D over its reference path, the joint errors below "
        "(delta_viz.animation; MP4 where an encoder exists, else GIF)")
    animation.add_argument("--animate", action="store_true",
                           help="write animation_<scenario>_<law>.mp4 (or .gif) of every "
                           "bag into --out (default: the current folder)")
    animation.add_argument("--animate-per-scenario", action="store_true",
                           help="only the first bag of each scenario (implies --animate)")
    animation.add_argument("--speed", type=float, default=1.0,
                           help="plant seconds per animation second (default 1: real time)")
    animation.add_argument("--fps", type=float, default=15.0,
                           help="frames per second of the animation (default 15)")
    animation.add_argument("--animate-format", choices=("auto", "mp4", "gif"), default="auto",
                           help="auto (default): MP4 if an encoder exists, else GIF")
    animation.add_argument("--no-progress", action="store_true",
                           help="no progress bar on stderr")
    parser.add_argument("--timing", action="store_true", help="print the time taken")
    parser.add_argument("--debug", action="store_true", help="tracebacks instead of one line")
    return parser


class _ArgumentError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise _ArgumentError(message)


def animation_jobs(tables: Sequence[object], args: argparse.Namespace) -> list[object]:
    """The animations asked for by ``--animate`` / ``--animate-per-scenario``, checked."""
    from delta_common.robot_config import load_robot_config
    from delta_viz.animation import AnimationError, AnimationJob, RunTrack
    from delta_viz.markers import SceneStyle

    style = SceneStyle.from_config(load_robot_config())
    folder = args.out if args.out is not None else Path.cwd()
    jobs: list[object] = []
    for table in tables:
        runs = table.runs[:1] if args.animate_per_scenario else table.runs
        for result in runs:
            series = result.series
            name = f"animation_{series.scenario}_{series.law}".replace("/", "_")
            job = AnimationJob(RunTrack.from_series(series, style), style, folder / name,
                               fps=args.fps, speed=args.speed, fmt=args.animate_format,
                               progress_label=None if args.no_progress else f"{PROG}: {name}")
            try:
                job.check()
            except AnimationError as exc:
                raise BagError(f"animation of {series.path}: {exc}") from None
            jobs.append(job)
    return jobs


def compare_report(tables: Sequence[object]) -> str:
    """The ``--compare`` text: :func:`delta_experiment.tables.format_tables` of the bags."""
    from delta_experiment.tables import format_tables

    results = {t.scenario: {r.label: r.metrics for r in t.runs}  # type: ignore[attr-defined]
               for t in tables}
    return format_tables(results, label="bags")


def run(argv: Sequence[str] | None = None) -> int:
    """Run the analysis; the exit status (0, or 2 for bad input)."""
    parser = build_parser()
    parser.__class__ = _Parser
    try:
        args = parser.parse_args(argv)
    except _ArgumentError as exc:
        print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    start = time.perf_counter()
    try:
        from delta_bag.analysis import analyse, csv_rows, json_report, markdown_report

        tables = analyse(args.bags, args.label, args.baseline)
        analysed = time.perf_counter()
        report = compare_report(tables) if args.compare else markdown_report(tables)
        written: list[Path] = []
        animations = None
        if args.animate or args.animate_per_scenario:
            from delta_viz.animation import BackgroundAnimations

            # In a worker process while this one draws the figures (one core each).
            animations = BackgroundAnimations(animation_jobs(tables, args),
                                              background=not args.no_figures)
        if args.out is not None:
            try:
                args.out.mkdir(parents=True, exist_ok=True)
                rows = csv_rows(tables)
                with (args.out / "metrics.csv").open("w", newline="", encoding="utf-8") as f:
                    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
                    writer.writeheader()
                    writer.writerows(rows)
                (args.out / "metrics.json").write_text(
                    json.dumps(json_report(tables), indent=2) + "\n", encoding="utf-8")
                written += [args.out / "metrics.csv", args.out / "metrics.json"]
                if not args.no_figures:
                    from delta_bag.figures import write_figures

                    written += write_figures(tables, args.out)
            except OSError as exc:
                raise BagError(f"cannot write to {args.out}: {exc.strerror or exc}") from None
        figured = time.perf_counter()
        if animations is not None:
            from delta_viz.animation import AnimationError

            try:
                written += animations.result()
            except AnimationError as exc:
                raise BagError(f"animation: {exc}") from None
    except Exception as exc:  # never a traceback for bad input
        return bad_input(PROG, f"analyse {', '.join(args.bags)}", exc, args.debug)
    sys.stdout.write(report)
    for path in written:
        print(f"wrote {path}")
    if args.timing:
        done = time.perf_counter()
        print(f"timing: analysis {analysed - start:.3f} s, reports and figures "
              f"{figured - analysed:.3f} s, animations {done - figured:.3f} s more",
              file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Console script ``delta_analyze``."""
    code = run(argv)
    if argv is None:
        sys.exit(code)
    return code


if __name__ == "__main__":
    main()
